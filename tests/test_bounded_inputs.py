"""The engine's own bounds, below the HTTP layer: physical camera limits, ray loops that end whatever the camera,
cooperative deadlines, and image decoding that is bounded and takes pixels as stored."""

from __future__ import annotations

import io
import threading

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from occupancy.camera import MAX_FOV_DEG, MIN_FOV_DEG, Camera, CameraError, validate_distortion, validate_intrinsics
from occupancy.deadline import Deadline, DeadlineExceeded
from occupancy.engine import MAX_CAMERA_DISTANCE_M, EngineError, OccupancyEngine, SourceView
from occupancy.grid import WorkspaceGrid
from occupancy.images import MAX_JPEG_SCANS, ImageError, decode_rgb, jpeg_scan_count
from occupancy.limits import DECODE_PASSES_PER_VIEW
from occupancy.model_files import DEFAULT_MODEL_DIR
from occupancy.render import AlphaGridMarch, max_samples_per_ray, sample_rays
from occupancy_client.protocol import ArrayError, decode_array, header_size, look_at

W, H = 64, 36


def _K(fx=50.0, fy=50.0, cx=32.0, cy=18.0, s=0.0):
    return np.array([[fx, s, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _focal_for_fov(fov_deg: float, size: int) -> float:
    return 0.5 * size / np.tan(np.deg2rad(fov_deg) / 2)


# ---------------------------------------------------------------- camera limits


@pytest.mark.parametrize("fov", [MIN_FOV_DEG + 0.01, 60.0, MAX_FOV_DEG - 0.01])
def test_fields_of_view_inside_the_limits_are_accepted(fov):
    validate_intrinsics(_K(fx=_focal_for_fov(fov, W), fy=_focal_for_fov(fov, H)), W, H)


@pytest.mark.parametrize("fov", [MIN_FOV_DEG - 0.01, MAX_FOV_DEG + 0.01])
@pytest.mark.parametrize("axis", ["x", "y"])
def test_fields_of_view_outside_the_limits_are_refused(fov, axis):
    K = _K(fx=_focal_for_fov(fov, W)) if axis == "x" else _K(fy=_focal_for_fov(fov, H))
    with pytest.raises(CameraError, match=f"f{axis}=.*field of view"):
        validate_intrinsics(K, W, H, "views[0].K")


@pytest.mark.parametrize(
    ("cx", "cy", "ok"),
    [(-2 * W, 18, True), (3 * W, 18, True), (-2 * W - 1, 18, False), (3 * W + 1, 18, False), (32, 3 * H + 1, False)],
)
def test_the_principal_point_may_lie_two_image_sizes_outside_the_image(cx, cy, ok):
    if ok:
        validate_intrinsics(_K(cx=cx, cy=cy), W, H)
    else:
        with pytest.raises(CameraError, match="principal point"):
            validate_intrinsics(_K(cx=cx, cy=cy), W, H)


def test_skew_larger_than_the_focal_length_is_refused():
    validate_intrinsics(_K(s=49.0), W, H)
    with pytest.raises(CameraError, match="skew"):
        validate_intrinsics(_K(s=51.0), W, H)


@pytest.mark.parametrize(
    ("coeffs", "ok"),
    [
        ([0.1, -0.2, 0.001, 0.001], True),
        ([100.0, -100.0, 1.0, -1.0, 100.0, 100.0, 100.0, 100.0], True),
        ([100.1, 0, 0, 0], False),
        ([0, 0, 1.01, 0], False),
        ([0, 0, 0, 0, 0, 0, 0, -1e6], False),
    ],
)
def test_distortion_coefficients_are_bounded(coeffs, ok):
    if ok:
        assert validate_distortion(coeffs) is not None
    else:
        with pytest.raises(CameraError, match="out of range"):
            validate_distortion(coeffs)


# ---------------------------------------------------------------- loops along rays end


BOX = WorkspaceGrid((-0.3, -0.4, 0.0), (0.3, 0.4, 0.3), 0.01)


def test_rays_without_a_usable_direction_never_hit():
    origins = np.zeros((5, 3))
    dirs = np.array([[0, 0, 0], [np.nan, 0, 1], [np.inf, 0, 0], [0, 0, 1], [1e-300, 0, 0]], float)
    _, t_far, hit = BOX.ray_intersect(origins, dirs)
    assert hit.tolist() == [False, False, False, True, True]
    assert np.all(np.isfinite(t_far[hit]))
    samples = sample_rays(origins, dirs, BOX, 0.005)
    assert samples.t.shape[1] <= max_samples_per_ray(BOX, 0.005)


@pytest.mark.parametrize("distance", [1e3, 1e17, 1e150])
def test_a_march_from_far_away_ends(distance):
    alpha = torch.zeros(BOX.shape)
    alpha[20:40, 30:50, 5:15] = 0.9
    march = AlphaGridMarch(alpha, BOX, 0.005)
    origins = np.array([[-distance, 0.0, 0.1], [-distance, 0.0, 0.1]])
    dirs = np.array([[1.0, 0.0, 0.0], [1.0, 1e-18, 0.0]])
    t_hit, hit, _ = march.march(origins, dirs, lambda points: torch.full((len(points),), 0.9))
    assert t_hit.shape == (2,)
    if distance < 1e6:
        assert hit.all()


# ---------------------------------------------------------------- deadlines in the engine


@pytest.fixture(scope="module")
def engine():
    return OccupancyEngine(DEFAULT_MODEL_DIR, threads=2)


def _view(seed: int = 0) -> SourceView:
    rgb = np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)
    f = _focal_for_fov(60, W)
    return SourceView(rgb, Camera(_K(fx=f, fy=f), W, H, look_at(np.array([-0.7, 0.0, 0.55]), np.array([0, 0, 0.1]))))


def test_an_expired_deadline_stops_encoding(engine):
    with pytest.raises(DeadlineExceeded) as err:
        engine.encode([_view()], deadline=Deadline(0.0))
    assert err.value.stage == "preprocess"


def test_a_deadline_passing_while_depth_rays_are_built_stops_before_the_next_camera_and_march(engine):
    """A lens model's inversion costs about 1 s per megapixel: the deadline is checked before each camera's rays
    and before each march, so 16 large distorted cameras stop at the check after the one that passes it."""
    ticks = iter(range(10**6))
    clock = lambda: float(next(ticks))  # noqa: E731 - one tick per check
    scene = engine.encode([_view()])
    f = _focal_for_fov(120, 560)
    wide = Camera(_K(fx=f, fy=f, cx=280, cy=280), 560, 560, look_at(np.array([0.0, -0.9, 0.6]), np.array([0, 0, 0.1])),
                  distortion=np.array([0.1, 0.01, 0.0, 0.0, 0.0]))  # fmt: skip
    assert not engine.depth_lattice(wide)  # too coarse for the lattice: every pixel is marched
    marched = []
    march = engine.workspace_march(scene, 0.01).march
    engine.workspace_march(scene, 0.01).march = lambda *a, **k: marched.append(len(a[0])) or march(*a, **k)
    scene.deadline = Deadline(3.0, clock=clock)  # the third check: depth's, the first call's rays', its march's
    with pytest.raises(DeadlineExceeded) as err:
        engine.depth_maps(scene, [wide] * 16)
    assert err.value.stage == "depth" and not marched


def test_occupancy_thresholds_below_float32s_resolution_of_alpha_are_refused(engine):
    scene = engine.encode([_view()])
    for threshold in (1e-300, 1e-7, 0.0, 1.5):
        with pytest.raises(EngineError) as err:
            engine.voxels(scene, voxel_size=0.05, threshold=threshold, encodings=("occupied_points",))
        assert err.value.field == "threshold"
        with pytest.raises(EngineError):
            engine.esdf(scene, voxel_size=0.05, threshold=threshold)
    every = engine.voxels(
        scene, voxel_size=0.05, threshold=1e-6, encodings=("state_u8", "alpha_f16", "occupied_points")
    )
    unseen = every.state == 255
    assert unseen.any() and np.all(every.alpha[unseen] == 0)
    # at the smallest threshold the unseen voxels' alpha 0 is not occupied: the points are the seen occupied voxels
    assert len(every.occupied_points) == int((every.state == 1).sum()) == int((every.alpha >= 1e-6).sum())


def test_query_points_and_sphere_centres_lie_within_a_bound_of_the_origin(engine):
    scene = engine.encode([_view()])
    alpha, inside = engine.query(scene, np.array([[0.0, 0.0, 0.1], [0.0, 9.9e5, 0.0]]))
    assert inside.tolist() == [True, False] and alpha[1] == 0
    with pytest.raises(EngineError, match="point 1 lies 2e\\+06 m from the origin"):
        engine.query(scene, np.array([[0.0, 0.0, 0.1], [0.0, 2e6, 0.0]]))
    with pytest.raises(EngineError, match="point 0 lies over 1.7e\\+308 m from the origin"):
        engine.query(scene, np.array([[1.7e308, 1.7e308, 1.7e308]]))
    with pytest.raises(EngineError) as err:
        engine.check_spheres(np.array([[0.0, 0.0, 0.1], [1.7e308, 0.0, 0.0]]), np.array([0.01, 0.01]), 0.2)
    assert err.value.loc == ("spheres", 1, "center")


def test_a_cancelled_deadline_stops_the_next_output(engine):
    cancel = threading.Event()
    scene = engine.encode([_view()], deadline=Deadline(None, cancel))
    engine.voxels(scene, voxel_size=0.05)
    cancel.set()
    with pytest.raises(DeadlineExceeded) as err:
        engine.voxels(scene, voxel_size=0.02)
    assert err.value.cancelled


def test_a_deadline_passing_inside_the_renderer_stops_it_between_chunks(engine):
    ticks = iter(range(10**6))
    clock = lambda: float(next(ticks))  # noqa: E731 - one tick per check
    scene = engine.encode([_view()])
    scene.deadline = Deadline(3.0, clock=clock)  # expires at the third check
    points = torch.zeros((5 * 65536, 3))
    with pytest.raises(DeadlineExceeded) as err:
        engine.alpha_at(scene, points)
    assert err.value.stage == "renderer"
    assert 0 < scene.mlp_points < len(points)


def test_cameras_far_from_the_workspace_are_refused(engine):
    view = _view()
    far = look_at(np.array([-(0.3 + MAX_CAMERA_DISTANCE_M + 0.5), 0.0, 0.55]), np.array([0.0, 0.0, 0.1]))
    with pytest.raises(EngineError) as err:
        engine.encode([SourceView(view.image_rgb, Camera(view.camera.K, W, H, far))])
    assert err.value.loc == ("views", 0, "T_world_cam") and "must be within" in err.value.problem
    assert err.value.field == "views[0].T_world_cam"
    with pytest.raises(EngineError) as err:  # the engine's own argument; the service names it outputs.depth[0]
        engine.validate_depth_cameras([Camera(view.camera.K, W, H, far)])
    assert err.value.loc == ("cameras", 0, "T_world_cam") and "must be within" in err.value.problem


def test_colour_pixels_have_their_own_limit(engine):
    cam = _view().camera.resized(320, 241)
    engine.validate_depth_cameras([cam], [False])
    with pytest.raises(EngineError, match="rgb: true"):
        engine.validate_depth_cameras([cam], [True])


# ---------------------------------------------------------------- decoding


def _jpeg(rgb: np.ndarray, **save) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, "JPEG", quality=95, **save)
    return buf.getvalue()


def _png(rgb: np.ndarray, **save) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, "PNG", **save)
    return buf.getvalue()


@pytest.mark.parametrize(("encode", "tag"), [(_jpeg, b"Exif"), (_png, b"eXIf")])
@pytest.mark.parametrize("orientation", [3, 6])
def test_exif_orientation_is_ignored_pixels_are_taken_as_stored(encode, tag, orientation):
    """JPEG's EXIF segment and PNG's eXIf chunk alike (OpenCV applies the PNG's unless told not to)."""
    rgb = np.zeros((36, 64, 3), np.uint8)
    rgb[:, :32] = 255  # left half white: a rotation would move it
    exif = Image.Exif()
    exif[0x0112] = orientation
    plain, rotated = encode(rgb), encode(rgb, exif=exif.tobytes())
    assert tag in rotated and tag not in plain
    out = decode_rgb(rotated, 10**6)
    assert out.shape == (36, 64, 3)
    np.testing.assert_array_equal(out, decode_rgb(plain, 10**6))
    assert out[:, :30].min() > 200 and out[:, 34:].max() < 50


@pytest.mark.parametrize(("encode", "mode"), [(_jpeg, "L"), (_png, "L"), (_png, "LA")])
def test_grey_images_are_refused(encode, mode):
    rgb = np.random.default_rng(0).integers(0, 256, (36, 64, 3), dtype=np.uint8)
    with pytest.raises(ImageError, match="grey"):
        decode_rgb(encode(np.asarray(Image.fromarray(rgb).convert(mode))), 10**6)


def test_colour_pngs_with_alpha_or_a_palette_are_read_as_their_colours():
    rgb = np.random.default_rng(0).integers(0, 256, (36, 64, 3), dtype=np.uint8)
    np.testing.assert_array_equal(decode_rgb(_png(rgb), 10**6), rgb)
    np.testing.assert_array_equal(decode_rgb(_png(np.asarray(Image.fromarray(rgb).convert("RGBA"))), 10**6), rgb)
    palette = Image.fromarray(rgb).convert("P")
    buf = io.BytesIO()
    palette.save(buf, "PNG")
    np.testing.assert_array_equal(decode_rgb(buf.getvalue(), 10**6), np.asarray(palette.convert("RGB")))


def test_jpeg_scans_are_capped_before_decoding():
    rgb = np.random.default_rng(0).integers(0, 256, (36, 64, 3), dtype=np.uint8)
    progressive = _jpeg(rgb, progressive=True)
    assert 2 <= jpeg_scan_count(progressive) <= MAX_JPEG_SCANS
    assert decode_rgb(progressive, 10**6).shape == (36, 64, 3)
    last = progressive.rindex(b"\xff\xda")
    bomb = progressive[:-2] + progressive[last:-2] * MAX_JPEG_SCANS + b"\xff\xd9"
    with pytest.raises(ImageError, match="scans, over the limit"):
        decode_rgb(bomb, 10**6)


def test_a_jpeg_with_damaged_data_is_refused_not_decoded_to_wrong_pixels():
    """Zeroed entropy-coded bytes decode with a libjpeg warning only; most pixels then come out wrong."""
    y, x = np.mgrid[0:216, 0:384]
    rgb = np.stack([x * 255 // 383, y * 255 // 215, (x + y) % 64 * 4], axis=-1).astype(np.uint8)
    good = _jpeg(rgb)
    start = good.rindex(b"\xff\xda") + 20
    damaged = good[:start] + bytes(len(good) // 4) + good[start + len(good) // 4 :]
    assert np.abs(decode_rgb(good, 10**6).astype(int) - rgb).mean() < 3
    with pytest.raises(ImageError, match="damaged JPEG"):
        decode_rgb(damaged, 10**6)


def test_a_requests_decode_work_is_counted_before_decoding(engine):
    """Pixels times scans: each image within its own limits, eight of them over the request's."""
    rgb = np.full((36, 64, 3), 128, np.uint8)
    progressive = _jpeg(rgb, progressive=True)
    cam = Camera(_K(), W, H, look_at(np.array([-0.7, 0.0, 0.55]), np.array([0.0, 0.0, 0.1])))
    assert engine.check_image(progressive, cam) == W * H * jpeg_scan_count(progressive)
    assert engine.check_image(cv2.imencode(".png", rgb)[1].tobytes(), cam) == W * H
    limit = engine.limits.max_decode_pixel_passes
    assert limit == engine.limits.max_views * engine.limits.max_image_pixels * DECODE_PASSES_PER_VIEW
    engine.check_decode_work(limit)
    with pytest.raises(EngineError, match="pixel passes to decode") as e:
        engine.check_decode_work(limit + 1)
    assert e.value.loc == ("views",)


def _segments(jpeg: bytes) -> list[bytes]:
    """The marker segments of an encoder's JPEG up to SOS, then SOS with the scan and EOI as one piece."""
    out, i = [], 2
    while jpeg[i + 1] != 0xDA:
        length = int.from_bytes(jpeg[i + 2 : i + 4], "big")
        out.append(jpeg[i : i + 2 + length])
        i += 2 + length
    return [*out, jpeg[i:]]


def _smuggled_jpeg(width: int, height: int) -> bytes:
    """A JPEG whose frame is width x height, laid out so that a reader taking FF 00 for a marker with a length
    jumps over the frame header into a comment holding a 64 x 36 one; libjpeg skips FF 00 and decodes the frame."""
    real = _segments(_jpeg(np.zeros((36, 64, 3), np.uint8)))
    sof = next(s for s in real if s[1] == 0xC0)
    sizes = ((width, height), (64, 36))
    big, decoy = (sof[:5] + h.to_bytes(2, "big") + w.to_bytes(2, "big") + sof[9:] for w, h in sizes)
    head = b"\xff\xd8\xff\x00" + big  # "FF 00" read as a marker: its length 0xFFC0 lands 0xFFC0 + 4 bytes in
    comment = bytearray(0xFFFF - 2)
    at = 4 + 0xFFC0 - (len(head) + 4)
    comment[at : at + len(decoy)] = decoy
    return head + b"\xff\xfe\xff\xff" + bytes(comment) + b"".join(s for s in real if s[1] not in (0xC0, 0xE0))


def test_a_jpeg_frame_hidden_behind_stuffed_bytes_is_measured_as_libjpeg_decodes_it():
    data = _smuggled_jpeg(640, 480)
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape[:2] == (480, 640)  # what the decoder allocates
    assert header_size(data) == (640, 480)
    with pytest.raises(ImageError, match="640x480 = 307200 pixels, over the limit of 100000"):
        decode_rgb(data, 100_000)


@pytest.mark.parametrize(
    "mangle",
    [
        lambda j: j[:2] + b"\xff" * 100 + j[2:],  # fill bytes before a marker
        lambda j: j[:2] + b"\xff\x00" + j[2:],  # a stuffed pair between markers
        lambda j: b"".join(s + b"junk" for s in _segments(j)[:-1]) + _segments(j)[-1],  # bytes between segments
        lambda j: j[:2] + b"\xff\xd8" + j[2:],  # a second SOI
        lambda j: j[:2] + b"\xff\x02\x00\x04ab" + j[2:],  # an unknown marker
        lambda j: j[:2] + b"\xff" * 5000 + j[2:],  # more fill than MAX_JPEG_GAP
        lambda j: j[:2] + b"\xff\xfe\x00\x02" * 2000 + j[2:],  # more segments than MAX_JPEG_SEGMENTS
    ],
)
def test_the_jpeg_header_size_is_the_decoders_or_none(mangle):
    data = mangle(_jpeg(np.zeros((36, 64, 3), np.uint8)))
    size = header_size(data)
    if size is not None:
        decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert decoded is not None and (decoded.shape[1], decoded.shape[0]) == size


def test_a_long_run_of_fill_bytes_is_refused_from_the_header():
    with pytest.raises(ImageError, match="header is truncated or unreadable"):
        decode_rgb(b"\xff\xd8" + b"\xff" * 20_000_000 + _jpeg(np.zeros((36, 64, 3), np.uint8))[2:], 10**6)


def test_an_array_shape_whose_size_wraps_around_int64_is_refused():
    with pytest.raises(ArrayError, match="needs 73786976294838206464") as e:
        decode_array({"dtype": "float32", "shape": [2**31, 2**31, 4], "data": ""})
    assert e.value.field == "data"


def test_images_over_the_pixel_limit_are_refused_from_the_header():
    rgb = np.zeros((300, 400, 3), np.uint8)
    with pytest.raises(ImageError, match="120000 pixels, over the limit of 100000"):
        decode_rgb(_jpeg(rgb), 100_000)
