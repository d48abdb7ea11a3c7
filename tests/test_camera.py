"""Camera geometry against OpenCV as the oracle (projection, undistortion, resizing) plus pose/intrinsics checks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from occupancy.camera import (
    Camera,
    CameraError,
    in_image_mask,
    intrinsics_from_fov,
    lattice_view_count,
    most_spread_views,
    pixels_to_grid_sample,
    project_points_torch,
    validate_intrinsics,
    validate_pose,
    workspace_window,
)
from occupancy.grid import WorkspaceGrid
from occupancy_client.protocol import invert_pose, look_at

W, H = 640, 480
K0 = np.array([[612.3, 0.0, 321.7], [0.0, 608.9, 238.2], [0.0, 0.0, 1.0]])

# Mild, realistic OpenCV coefficient sets: (k1, k2, p1, p2[, k3[, k4, k5, k6]]).
DISTORTIONS = {
    "none": None,
    "4": np.array([-0.21, 0.045, 8e-4, -6e-4]),
    "5": np.array([-0.27, 0.09, -5e-4, 9e-4, -0.015]),
    "8": np.array([0.35, -0.08, 6e-4, -4e-4, 0.01, 0.62, -0.05, 0.02]),
}
DISTORTED = [k for k in DISTORTIONS if k != "none"]

# Run undistortPoints to convergence (its default is a fixed 5 iterations).
CV_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, 1e-14)

SEEDS = [0, 1, 2, 3]


def random_pose(rng: np.random.Generator) -> np.ndarray:
    """A random rigid T_world_cam from cv2.Rodrigues of a random rotation vector."""
    rvec = rng.normal(size=3)
    rvec *= rng.uniform(0.0, np.pi) / np.linalg.norm(rvec)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = rng.uniform(-1.0, 1.0, size=3)
    return T


def cv_extrinsic(T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rvec, tvec) of T_cam_world, as cv2.projectPoints wants them."""
    T_cam_world = np.linalg.inv(T_world_cam)
    return cv2.Rodrigues(T_cam_world[:3, :3])[0], T_cam_world[:3, 3].copy()


def points_in_view(rng: np.random.Generator, T_world_cam: np.ndarray, n: int = 200) -> np.ndarray:
    """World points (n, 3) in front of the camera whose normalised coordinates fall roughly inside the image."""
    z = rng.uniform(0.2, 4.0, size=n)
    x = rng.uniform(-0.5, 0.5, size=n) * z
    y = rng.uniform(-0.38, 0.38, size=n) * z
    p_cam = np.stack([x, y, z], axis=1)
    return p_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


def make_camera(rng: np.random.Generator, dist_key: str = "none") -> Camera:
    return Camera(K0, W, H, random_pose(rng), DISTORTIONS[dist_key], name="cam")


def cv_dist(dist: np.ndarray | None) -> np.ndarray:
    return np.zeros(5) if dist is None else dist


# ---------------------------------------------------------------- projection


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("dist_key", list(DISTORTIONS))
def test_project_matches_cv2_project_points(seed, dist_key):
    rng = np.random.default_rng(seed)
    cam = make_camera(rng, dist_key)
    pts = points_in_view(rng, cam.T_world_cam)
    rvec, tvec = cv_extrinsic(cam.T_world_cam)
    expected, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, tvec, K0, cv_dist(DISTORTIONS[dist_key]))
    uv, z = cam.project(pts)
    np.testing.assert_allclose(uv, expected.reshape(-1, 2), rtol=0, atol=1e-4)
    # z-depth is the optical-axis coordinate in the camera frame
    p_cam = pts @ cam.T_cam_world[:3, :3].T + cam.T_cam_world[:3, 3]
    np.testing.assert_allclose(z, p_cam[:, 2], rtol=0, atol=1e-12)


def test_project_principal_point_and_pixel_centre_convention():
    # A point on the optical axis lands exactly on (cx, cy): pixel (0, 0) is the centre of the top-left pixel.
    cam = Camera(K0, W, H, np.eye(4))
    uv, z = cam.project(np.array([[0.0, 0.0, 2.0], [0.1, -0.05, 1.0]]))
    np.testing.assert_allclose(uv[0], K0[:2, 2], atol=1e-12)
    np.testing.assert_allclose(uv[1], [K0[0, 0] * 0.1 + K0[0, 2], K0[1, 1] * -0.05 + K0[1, 2]], atol=1e-12)
    np.testing.assert_allclose(z, [2.0, 1.0])


def test_project_behind_camera_is_nan():
    cam = Camera(K0, W, H, np.eye(4), DISTORTIONS["5"])
    uv, z = cam.project(np.array([[0.1, 0.1, -1.0], [0.0, 0.0, 0.0], [0.1, 0.1, 1.0]]))
    assert np.all(np.isnan(uv[:2]))
    assert np.all(np.isfinite(uv[2]))
    np.testing.assert_allclose(z, [-1.0, 0.0, 1.0])


def test_projection_matrix_is_K_R_t():
    rng = np.random.default_rng(7)
    cam = make_camera(rng)
    pts = points_in_view(rng, cam.T_world_cam)
    homo = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ cam.projection_matrix.T
    uv, _ = cam.project(pts)
    np.testing.assert_allclose(homo[:, :2] / homo[:, 2:], uv, atol=1e-9)


# ---------------------------------------------------------------- undistortion / back-projection


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("dist_key", list(DISTORTIONS))
def test_pixels_to_normalized_matches_cv2_undistort_points(seed, dist_key):
    rng = np.random.default_rng(seed)
    cam = make_camera(rng, dist_key)
    # pixels all over the (distorted) image, corners included
    uv = np.concatenate(
        [
            rng.uniform([-0.5, -0.5], [W - 0.5, H - 0.5], size=(300, 2)),
            np.array([[-0.5, -0.5], [W - 0.5, -0.5], [-0.5, H - 0.5], [W - 0.5, H - 0.5]]),
        ]
    )
    expected = cv2.undistortPoints(
        uv.reshape(-1, 1, 2), K0, cv_dist(DISTORTIONS[dist_key]), criteria=CV_CRITERIA
    ).reshape(-1, 2)
    np.testing.assert_allclose(cam.pixels_to_normalized(uv), expected, rtol=0, atol=1e-6)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("dist_key", list(DISTORTIONS))
def test_project_backproject_round_trip(seed, dist_key):
    rng = np.random.default_rng(seed)
    cam = make_camera(rng, dist_key)
    pts = points_in_view(rng, cam.T_world_cam)
    uv, z = cam.project(pts)
    np.testing.assert_allclose(cam.backproject(uv, z), pts, rtol=0, atol=1e-6)
    # and the undistorted normalised coordinates are the true x/z, y/z
    p_cam = pts @ cam.T_cam_world[:3, :3].T + cam.T_cam_world[:3, 3]
    np.testing.assert_allclose(cam.pixels_to_normalized(uv), p_cam[:, :2] / p_cam[:, 2:], rtol=0, atol=1e-9)


def test_backproject_uses_z_depth_not_ray_length():
    cam = Camera(K0, W, H, np.eye(4))
    p = cam.backproject(np.array([[0.0, 0.0]]), np.array([2.0]))
    assert p[0, 2] == pytest.approx(2.0)
    assert np.linalg.norm(p[0]) > 2.0


# ---------------------------------------------------------------- rays


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("dist_key", ["none", "5", "8"])
def test_rays(seed, dist_key):
    rng = np.random.default_rng(seed)
    cam = make_camera(rng, dist_key)
    uv = rng.uniform([-0.5, -0.5], [W - 0.5, H - 0.5], size=(500, 2))
    origins, dirs, z_scale = cam.rays(uv)
    assert origins.shape == dirs.shape == (500, 3) and z_scale.shape == (500,)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(origins, np.broadcast_to(cam.center_world, origins.shape), atol=0)
    assert np.all((z_scale > 0) & (z_scale <= 1.0))
    t = rng.uniform(0.1, 5.0, size=500)
    p = origins + t[:, None] * dirs
    p_cam = p @ cam.T_cam_world[:3, :3].T + cam.T_cam_world[:3, 3]
    np.testing.assert_allclose(p_cam[:, 2], t * z_scale, rtol=0, atol=1e-9)
    # the point along the ray projects back onto its pixel
    uv_back, z = cam.project(p)
    np.testing.assert_allclose(uv_back, uv, rtol=0, atol=1e-6)
    np.testing.assert_allclose(z, t * z_scale, rtol=0, atol=1e-9)


def test_rays_default_covers_all_pixels_row_major():
    cam = Camera(K0, W, H, np.eye(4)).resized(8, 6)
    origins, dirs, z_scale = cam.rays()
    assert dirs.shape == (48, 3)
    uv, _ = cam.project(origins + dirs)
    np.testing.assert_allclose(uv[:3], [[0, 0], [1, 0], [2, 0]], atol=1e-9)
    np.testing.assert_allclose(uv[8], [0, 1], atol=1e-9)
    np.testing.assert_allclose(uv[-1], [7, 5], atol=1e-9)


# ---------------------------------------------------------------- resizing


@pytest.mark.parametrize("size", [(320, 240), (160, 120), (1280, 960), (500, 300)])
def test_resized_half_pixel_rule(size):
    K = K0.copy()
    K[0, 1] = 0.7  # skew scales with x
    cam = Camera(K, W, H, random_pose(np.random.default_rng(3)), DISTORTIONS["4"])
    w2, h2 = size
    small = cam.resized(w2, h2)
    sx, sy = w2 / W, h2 / H
    assert (small.width, small.height) == (w2, h2)
    np.testing.assert_allclose(small.K[0], [K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5])
    np.testing.assert_allclose(small.K[1], [0.0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5])
    np.testing.assert_array_equal(small.K[2], [0, 0, 1])
    np.testing.assert_array_equal(small.T_world_cam, cam.T_world_cam)
    np.testing.assert_array_equal(small.distortion, cam.distortion)
    # the pixel-area mapping: u' = (u + 0.5) W'/W - 0.5 for every projected point (with distortion)
    pts = points_in_view(np.random.default_rng(4), cam.T_world_cam)
    uv, _ = cam.project(pts)
    uv2, _ = small.project(pts)
    np.testing.assert_allclose(uv2, (uv + 0.5) * [sx, sy] - 0.5, rtol=0, atol=1e-9)


def _blob_image(width: int, height: int, center: np.ndarray, sigma: float) -> np.ndarray:
    """A float32 Gaussian blob sampled at pixel centres (pixel (0, 0) is the centre of the top-left pixel)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    r2 = (u - center[0]) ** 2 + (v - center[1]) ** 2
    return np.exp(-0.5 * r2 / sigma**2).astype(np.float32)


def _centroid(img: np.ndarray) -> np.ndarray:
    v, u = np.mgrid[0 : img.shape[0], 0 : img.shape[1]].astype(np.float64)
    w = img.astype(np.float64)
    return np.array([(u * w).sum() / w.sum(), (v * w).sum() / w.sum()])


@pytest.mark.parametrize("factor", [2, 4])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_resized_matches_cv2_resize_inter_area(factor, seed):
    rng = np.random.default_rng(seed)
    cam = make_camera(rng)
    # a world point whose projection is a subpixel position well inside the image
    uv0 = rng.uniform([100.0, 80.0], [W - 100.0, H - 80.0]) + rng.uniform(0, 1, 2)
    point = cam.backproject(uv0[None], np.array([1.3]))
    img = _blob_image(W, H, cam.project(point)[0][0], sigma=4.0)
    np.testing.assert_allclose(_centroid(img), uv0, atol=1e-6)  # the centroid locates the blob exactly

    small_img = cv2.resize(img, (W // factor, H // factor), interpolation=cv2.INTER_AREA)
    small = cam.resized(W // factor, H // factor)
    uv_small, _ = small.project(point)
    np.testing.assert_allclose(_centroid(small_img), uv_small[0], rtol=0, atol=1e-4)

    # the naive rule cx' = cx * W'/W is off by (1 - 1/factor) / 2 px, which this test would catch
    naive = uv0 / factor
    assert np.all(np.abs(_centroid(small_img) - naive) > 0.2)


def _textured_image(seed: int) -> np.ndarray:
    """RGB uint8 (H, W, 3): smoothed noise, texture at every scale a few pixels and up."""
    noise = np.random.default_rng(seed).uniform(0, 255, (H, W, 3)).astype(np.float32)
    return np.clip(cv2.GaussianBlur(noise, (0, 0), 2.0) * 4 - 382, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("dist_key", DISTORTED)
def test_undistort_image_is_cv2_undistort_keeping_k(dist_key):
    """`undistort_image` is cv2.undistort with the camera's own K as the new camera matrix (not cv2's
    getOptimalNewCameraMatrix), which is what `undistorted()` promises: same K, same size, no distortion."""
    cam = Camera(K0, W, H, np.eye(4), DISTORTIONS[dist_key])
    und = cam.undistorted()
    assert und.distortion is None and (und.width, und.height) == (W, H)
    np.testing.assert_array_equal(und.K, cam.K)
    img = _textured_image(DISTORTED.index(dist_key))
    assert img.std() > 40
    out = cam.undistort_image(img)
    np.testing.assert_array_equal(out, cv2.undistort(img, K0, DISTORTIONS[dist_key], None, K0))
    # cv2's float remap of the same rectification (no fixed-point maps) agrees to interpolation rounding
    maps = cv2.initUndistortRectifyMap(K0, DISTORTIONS[dist_key], None, K0, (W, H), cv2.CV_32FC1)
    ref = cv2.remap(img, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    diff = np.abs(out.astype(int) - ref.astype(int))
    assert np.percentile(diff, 99) <= 2 and diff.mean() < 0.5
    assert np.abs(out.astype(int) - img.astype(int)).mean() > 5  # the distortion moves the texture
    assert und.undistort_image(img) is img
    # all-zero coefficients mean "no distortion"
    assert Camera(K0, W, H, np.eye(4), np.zeros(5)).distortion is None


@pytest.mark.parametrize("skew", [0.0, 40.0])
@pytest.mark.parametrize("dist_key", DISTORTED)
def test_undistort_image_puts_a_blob_where_the_pinhole_camera_projects_it(dist_key, skew):
    """A blob rendered through the lens model (each distorted pixel shows the point its ray undistorts to) sits, after
    `undistort_image`, at the undistorted camera's pinhole projection; before, the lens moves it by pixels. With a
    skew too: the source images and the depth cameras read one lens model (cv2.undistort's map leaves the skew's
    term out of the distorted pixel, up to 14 px at s = 40 here)."""
    K = K0.copy()
    K[0, 1] = skew
    cam = Camera(K, W, H, np.eye(4), DISTORTIONS[dist_key])
    uv_pinhole = np.array([520.3, 371.8])
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    xy = cam.pixels_to_normalized(np.stack([u.ravel(), v.ravel()], axis=1))
    uv_seen = (xy @ K[:2, :2].T + K[:2, 2]).reshape(H, W, 2)
    distorted = np.exp(-0.5 * ((uv_seen - uv_pinhole) ** 2).sum(-1) / 3.0**2).astype(np.float32)
    assert np.linalg.norm(_centroid(distorted) - uv_pinhole) > 2.0
    np.testing.assert_allclose(_centroid(cam.undistort_image(distorted)), uv_pinhole, atol=0.02)


@pytest.mark.parametrize(
    "coefficients",
    [[-0.4, 0.2, 0.0, 0.0], [0.5, 0.0, 0.0, 0.0], [100.0, 0.0, 0.0, 0.0], [-0.3, 0.1, 0.001, -0.002, 0.02]],
)
def test_strong_lens_models_invert_exactly_at_every_pixel(coefficients):
    """Newton's method (with a homotopy from the axis) where fixed-point iteration, OpenCV's, is pixels off."""
    cam = Camera(intrinsics_from_fov(320, 240, 100.0, 160.0, 120.0), 320, 240, np.eye(4), np.array(coefficients))
    v, u = np.mgrid[0:240, 0:320].astype(np.float64)
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    uv_back, _ = cam.project(cam.backproject(uv, np.ones(len(uv))))
    np.testing.assert_allclose(uv_back, uv, atol=1e-5)


@pytest.mark.parametrize("coefficients", [[-0.4, 0.0, 0.0, 0.0], [0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 100.0]])
def test_a_lens_model_that_folds_inside_the_image_is_refused(coefficients):
    K = intrinsics_from_fov(320, 240, 100.0, 160.0, 120.0)
    with pytest.raises(CameraError, match="does not invert over the image") as e:
        Camera(K, 320, 240, np.eye(4), np.array(coefficients))
    assert e.value.field == "distortion"
    centre = K.copy()
    centre[:2, 2] = [20.0, 15.0]
    Camera(centre, 40, 30, np.eye(4), np.array(coefficients))  # the image's centre, where the model has not folded


def test_a_pixel_on_the_rational_models_pole_still_gets_its_ray():
    """k4 = -100 puts the rational term's pole at r = 0.1, where pixel (74, 48) lies: Newton's first guess (the
    distorted point itself) meets the pole, and the homotopy from the axis finds the ray inside it."""
    cam = Camera(np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]]), 128, 96, np.eye(4), [0, 0, 0, 0, 0, -100, 0, 0])
    _, dirs, _ = cam.rays()
    assert np.all(np.isfinite(dirs))
    uv = np.array([[74.0, 48.0]])
    xy = cam.pixels_to_normalized(uv)
    assert 0.0 < xy[0, 0] < 0.1 and xy[0, 1] == 0.0
    np.testing.assert_allclose(cam.project(cam.backproject(uv, np.ones(1)))[0], uv, atol=1e-6)


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros(6), np.array([0.1, np.nan, 0, 0])])
def test_bad_distortion_rejected(bad):
    with pytest.raises(CameraError) as e:
        Camera(K0, W, H, np.eye(4), bad)
    assert e.value.field == "distortion"


# ---------------------------------------------------------------- poses


def _reject(T, field_name="views[2].T_world_cam"):
    with pytest.raises(CameraError) as e:
        validate_pose(T, field_name)
    assert e.value.field == field_name
    assert str(e.value).startswith(field_name + ": ")
    return e.value


@pytest.mark.parametrize("seed", SEEDS)
def test_validate_pose_accepts_rigid_and_returns_float64(seed):
    T = random_pose(np.random.default_rng(seed))
    out = validate_pose(T.astype(np.float32))
    assert out.dtype == np.float64 and out.shape == (4, 4)
    np.testing.assert_allclose(out, T, atol=1e-6)
    # as does a list of lists, and a pose within the orthonormality tolerance
    validate_pose(T.tolist())
    T2 = T.copy()
    T2[:3, :3] *= 1 + 1e-6
    validate_pose(T2)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("where", [(0, 0), (1, 3), (3, 3)])
def test_validate_pose_rejects_non_finite(value, where):
    T = random_pose(np.random.default_rng(0))
    T[where] = value
    assert "non-finite" in _reject(T).problem


@pytest.mark.parametrize("kind", ["scaled", "sheared", "rank_deficient"])
def test_validate_pose_rejects_non_orthonormal(kind):
    T = random_pose(np.random.default_rng(1))
    if kind == "scaled":
        T[:3, :3] *= 1.01
    elif kind == "sheared":
        T[:3, :3] = T[:3, :3] @ np.array([[1, 0.05, 0], [0, 1, 0], [0, 0, 1]])
    else:
        T[:3, 2] = 0.0
    assert "orthonormal" in _reject(T).problem


@pytest.mark.parametrize("column", [0, 1, 2])
def test_validate_pose_rejects_reflection(column):
    T = random_pose(np.random.default_rng(2))
    T[:3, column] *= -1
    assert np.isclose(np.linalg.det(T[:3, :3]), -1)
    assert "det" in _reject(T).problem
    T = np.diag([1.0, 1.0, 1.0, 1.0])
    T[column, column] = -1
    _reject(T)


@pytest.mark.parametrize("row", [[0, 0, 0, 2], [0.1, 0, 0, 1], [0, 0, 1, 1], [0, 0, 0, 0]])
def test_validate_pose_rejects_bad_bottom_row(row):
    T = random_pose(np.random.default_rng(3))
    T[3] = row
    assert "bottom row" in _reject(T).problem


@pytest.mark.parametrize("shape", [(3, 4), (4, 3), (16,), (1, 4, 4), (0,)])
def test_validate_pose_rejects_wrong_shape(shape):
    assert "4x4" in _reject(np.zeros(shape)).problem


def test_camera_pose_errors_name_their_field():
    T = np.eye(4)
    T[0, 0] = -1
    with pytest.raises(CameraError) as e:
        Camera(K0, W, H, T)
    assert e.value.field == "T_world_cam"
    with pytest.raises(CameraError) as e:
        Camera.from_T_cam_world(K0, W, H, T)
    assert e.value.field == "T_cam_world"


@pytest.mark.parametrize("seed", SEEDS)
def test_invert_pose_round_trip(seed):
    T = random_pose(np.random.default_rng(seed))
    inv = invert_pose(T)
    np.testing.assert_allclose(inv, np.linalg.inv(T), atol=1e-12)
    np.testing.assert_allclose(T @ inv, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(invert_pose(inv), T, atol=1e-12)
    validate_pose(inv)


@pytest.mark.parametrize("seed", SEEDS)
def test_from_T_cam_world_equivalent(seed):
    rng = np.random.default_rng(seed)
    T_world_cam = random_pose(rng)
    a = Camera(K0, W, H, T_world_cam, DISTORTIONS["5"], name="a")
    b = Camera.from_T_cam_world(K0, W, H, np.linalg.inv(T_world_cam), DISTORTIONS["5"], name="a")
    np.testing.assert_allclose(b.T_world_cam, a.T_world_cam, atol=1e-12)
    np.testing.assert_allclose(b.T_cam_world, np.linalg.inv(T_world_cam), atol=1e-12)
    np.testing.assert_allclose(b.center_world, T_world_cam[:3, 3], atol=1e-12)
    assert b.name == "a"
    pts = points_in_view(rng, T_world_cam)
    np.testing.assert_allclose(b.project(pts)[0], a.project(pts)[0], atol=1e-9)


def test_look_at_is_a_valid_optical_frame():
    eye, target = np.array([0.8, 0.3, 0.6]), np.array([0.0, 0.0, 0.05])
    T = look_at(eye, target)
    validate_pose(T)
    cam = Camera(K0, W, H, T)
    uv, z = cam.project(target[None])
    np.testing.assert_allclose(uv[0], K0[:2, 2], atol=1e-9)  # the target is on the optical axis
    assert z[0] == pytest.approx(np.linalg.norm(target - eye))
    # image "up" (-y of the optical frame) points toward world +z
    assert T[2, 1] < 0


def test_to_dict_round_trip():
    cam = Camera(K0, W, H, random_pose(np.random.default_rng(5)), DISTORTIONS["8"], name="head")
    d = cam.to_dict()
    back = Camera(np.array(d["K"]), d["width"], d["height"], np.array(d["T_world_cam"]), d["distortion"], d["name"])
    np.testing.assert_array_equal(back.K, cam.K)
    np.testing.assert_array_equal(back.T_world_cam, cam.T_world_cam)
    np.testing.assert_array_equal(back.distortion, cam.distortion)
    assert "distortion" not in Camera(K0, W, H, np.eye(4)).to_dict()


# ---------------------------------------------------------------- intrinsics


@pytest.mark.parametrize(
    "index,value",
    [((0, 0), 0.0), ((0, 0), -500.0), ((1, 1), 0.0), ((1, 1), -1e-9)],
)
def test_validate_intrinsics_rejects_non_positive_focal(index, value):
    K = K0.copy()
    K[index] = value
    with pytest.raises(CameraError) as e:
        validate_intrinsics(K, W, H, "views[0].K")
    assert e.value.field == "views[0].K"
    assert "focal" in e.value.problem


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("index", [(0, 0), (1, 1), (0, 2), (1, 2), (2, 2)])
def test_validate_intrinsics_rejects_non_finite(index, value):
    K = K0.copy()
    K[index] = value
    with pytest.raises(CameraError) as e:
        validate_intrinsics(K, W, H)
    assert e.value.field == "K"
    assert "non-finite" in e.value.problem


@pytest.mark.parametrize("K", [np.eye(2), np.zeros((3, 4)), np.array([[600, 0, 320], [0, 600, 240], [0, 0, 2.0]])])
def test_validate_intrinsics_rejects_bad_layout(K):
    with pytest.raises(CameraError) as e:
        validate_intrinsics(K, W, H)
    assert e.value.field == "K"


@pytest.mark.parametrize("width,height,field_name", [(0, 480, "width"), (640, -1, "height")])
def test_validate_intrinsics_rejects_bad_size(width, height, field_name):
    with pytest.raises(CameraError) as e:
        validate_intrinsics(K0, width, height)
    assert e.value.field == field_name


def test_camera_intrinsics_error_names_K():
    K = K0.copy()
    K[0, 0] = -1
    with pytest.raises(CameraError) as e:
        Camera(K, W, H, np.eye(4))
    assert e.value.field == "K"


def test_intrinsics_from_fov():
    K = intrinsics_from_fov(640, 480, 90.0, 320.0, 239.0)
    assert K[0, 0] == pytest.approx(320.0) and K[1, 1] == pytest.approx(320.0)
    assert (K[0, 2], K[1, 2]) == (320.0, 239.0)
    validate_intrinsics(K, 640, 480)


# ---------------------------------------------------------------- torch helpers


def test_project_points_torch_matches_camera_project():
    rng = np.random.default_rng(11)
    cams = [make_camera(rng) for _ in range(3)]
    pts = np.concatenate([points_in_view(rng, c.T_world_cam, 100) for c in cams])
    P = torch.from_numpy(np.stack([c.projection_matrix for c in cams]))
    uv_t, z_t = project_points_torch(torch.from_numpy(pts), P)
    assert uv_t.shape == (3, len(pts), 2) and z_t.shape == (3, len(pts))
    assert uv_t.dtype == torch.float64
    for v, cam in enumerate(cams):
        uv, z = cam.project(pts)
        front = z > 1e-3
        np.testing.assert_allclose(uv_t[v].numpy()[front], uv[front], rtol=0, atol=1e-4)
        np.testing.assert_allclose(z_t[v].numpy(), z, rtol=0, atol=1e-9)


def test_project_points_torch_stays_float32_under_bf16_autocast():
    """Training runs under bf16 autocast; the projection of voxel centres and ray samples into the source views
    must not round to bf16 there (0.5 px off on average), since the exported graphs project in float32."""
    rng = np.random.default_rng(12)
    cams = [make_camera(rng) for _ in range(3)]
    pts = torch.from_numpy(np.concatenate([points_in_view(rng, c.T_world_cam, 200) for c in cams])).float()
    P = torch.from_numpy(np.stack([c.projection_matrix for c in cams])).float()
    uv, z = project_points_torch(pts, P)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        uv_a, z_a = project_points_torch(pts, P)
    assert uv_a.dtype == torch.float32 and z_a.dtype == torch.float32
    assert torch.equal(uv_a, uv) and torch.equal(z_a, z)


def _lattice_cameras() -> tuple[WorkspaceGrid, list[Camera]]:
    """A workspace grid and three cameras: one outside the box, one whose frustum cuts it, one inside it (so some
    voxels lie behind it)."""
    grid = WorkspaceGrid((-0.3, -0.4, 0.0), (0.3, 0.4, 0.3), 0.01)
    eyes = [(0.6, 0.0, 0.5), (0.1, 0.6, 0.15), (0.0, 0.05, 0.12)]
    return grid, [Camera(K0, W, H, look_at(np.array(e), np.array([0.0, -0.1, 0.1]))) for e in eyes]


def test_lattice_view_count_is_in_image_mask_of_the_projected_centres():
    """The engine's frustum count of a voxel grid gives, at every centre, the views that in_image_mask of
    project_points_torch (the cost volume's mask) finds, to the last voxel."""
    grid, cams = _lattice_cameras()
    P = np.stack([c.projection_matrix for c in cams])
    size = np.array([[c.width, c.height] for c in cams])
    uv, z = project_points_torch(torch.from_numpy(grid.centers()).float(), torch.from_numpy(P).float())
    inside = in_image_mask(uv, z, torch.from_numpy(size).float())
    count = lattice_view_count(grid.axis_centers(), P, size)
    assert count.shape == grid.shape
    assert np.array_equal(count, inside.sum(0).view(grid.shape).numpy())
    assert set(np.unique(count)) == {0, 1, 2, 3}


def test_lattice_view_count_with_surfaces_keeps_the_views_not_behind_them():
    """With a depth map per view, a view counts where its nearest pixel's surface (+ tol) is not in front of the
    voxel centre; inf depth (no surface) keeps every voxel in the frustum."""
    grid, cams = _lattice_cameras()
    rng = np.random.default_rng(3)
    depths = [rng.uniform(0.1, 0.9, (H, W)).astype(np.float32) for _ in cams]
    depths[2][:, : W // 2] = np.inf
    P = np.stack([c.projection_matrix for c in cams])
    size = np.array([[c.width, c.height] for c in cams])
    uv, z = project_points_torch(torch.from_numpy(grid.centers()).float(), torch.from_numpy(P).float())
    inside = in_image_mask(uv, z, torch.from_numpy(size).float())
    expected = torch.zeros(grid.num_voxels, dtype=torch.int64)
    for v, depth in enumerate(depths):
        col = uv[v, :, 0].round().clamp(0, W - 1).long()
        row = uv[v, :, 1].round().clamp(0, H - 1).long()
        expected += inside[v] & (z[v] <= torch.from_numpy(depth)[row, col] + 0.015)
    count = lattice_view_count(grid.axis_centers(), P, size, depths, 0.015)
    assert np.array_equal(count, expected.view(grid.shape).numpy())
    frustum = lattice_view_count(grid.axis_centers(), P, size)
    assert (count < frustum).any()
    no_surface = [np.full((H, W), np.inf, np.float32)] * len(cams)
    assert np.array_equal(lattice_view_count(grid.axis_centers(), P, size, no_surface, 0.0), frustum)


def _sample(image: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear grid_sample of image (1, C, H, W) at pixels uv (N, 2) -> (C, N)."""
    size = torch.tensor([[image.shape[-1], image.shape[-2]]])
    grid = pixels_to_grid_sample(uv[None], size)  # (1, N, 2)
    out = F.grid_sample(image, grid[:, :, None, :], mode="bilinear", align_corners=False)
    return out[0, :, :, 0]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_grid_sample_at_integer_pixels_is_direct_lookup(dtype):
    g = torch.Generator().manual_seed(0)
    h, w = 37, 53
    image = torch.rand(1, 3, h, w, generator=g, dtype=dtype)
    u = torch.randint(0, w, (400,), generator=g)
    v = torch.randint(0, h, (400,), generator=g)
    # include all four corners and the edges
    u = torch.cat([u, torch.tensor([0, w - 1, 0, w - 1])])
    v = torch.cat([v, torch.tensor([0, 0, h - 1, h - 1])])
    out = _sample(image, torch.stack([u, v], dim=1).to(dtype))
    expected = image[0][:, v, u]
    # (2u + 1) / W - 1 and grid_sample's un-normalisation round-trip through floating point, so the
    # bilinear weights are 1 and 0 only up to rounding: direct lookup to 1e-12 (float64), 1e-5 (float32).
    atol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(out, expected, rtol=0, atol=atol)


def test_grid_sample_at_half_pixels_averages_neighbours():
    g = torch.Generator().manual_seed(1)
    h, w = 29, 41
    image = torch.rand(1, 2, h, w, generator=g, dtype=torch.float64)
    u = torch.randint(0, w - 1, (300,), generator=g)
    v = torch.randint(0, h - 1, (300,), generator=g)
    uf, vf = u.double(), v.double()
    img = image[0]
    # half-way in u
    out = _sample(image, torch.stack([uf + 0.5, vf], dim=1))
    torch.testing.assert_close(out, 0.5 * (img[:, v, u] + img[:, v, u + 1]), rtol=0, atol=1e-12)
    # half-way in v
    out = _sample(image, torch.stack([uf, vf + 0.5], dim=1))
    torch.testing.assert_close(out, 0.5 * (img[:, v, u] + img[:, v + 1, u]), rtol=0, atol=1e-12)
    # the middle of four pixels
    out = _sample(image, torch.stack([uf + 0.5, vf + 0.5], dim=1))
    quad = img[:, v, u] + img[:, v, u + 1] + img[:, v + 1, u] + img[:, v + 1, u + 1]
    torch.testing.assert_close(out, 0.25 * quad, rtol=0, atol=1e-12)


def test_pixels_to_grid_sample_formula_per_view():
    uv = torch.tensor([[[-0.5, -0.5], [0.0, 0.0], [7.5, 5.5]], [[-0.5, -0.5], [15.5, 3.5], [7.5, 1.5]]])
    size = torch.tensor([[8, 6], [16, 4]])
    grid = pixels_to_grid_sample(uv, size)
    expected = torch.tensor(
        [[[-1.0, -1.0], [1 / 8 - 1, 1 / 6 - 1], [1.0, 1.0]], [[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]]
    )
    torch.testing.assert_close(grid, expected)


def test_in_image_mask_boundaries():
    eps = 1e-9
    w, h = 8, 6
    uv = torch.tensor(
        [
            [-0.5, -0.5],  # top-left image corner: inside
            [w - 0.5, h - 0.5],  # bottom-right corner: inside
            [-0.5 - eps, 2.0],  # just left
            [w - 0.5 + eps, 2.0],  # just right
            [3.0, -0.5 - eps],  # just above
            [3.0, h - 0.5 + eps],  # just below
            [3.0, 2.0],  # centre, but see z below
            [3.0, 2.0],
            [3.0, 2.0],
        ],
        dtype=torch.float64,
    )[None]
    z = torch.tensor([[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, -2.0]], dtype=torch.float64)
    mask = in_image_mask(uv, z, torch.tensor([[w, h]]))
    assert mask.dtype == torch.bool and mask.shape == (1, 9)
    assert mask[0].tolist() == [True, True, False, False, False, False, True, False, False]


def test_in_image_mask_with_projected_points_behind_camera():
    cam = Camera(K0, W, H, np.eye(4))
    pts = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [10.0, 0.0, 1.0]], dtype=torch.float64)
    P = torch.from_numpy(cam.projection_matrix)[None]
    uv, z = project_points_torch(pts, P)
    assert in_image_mask(uv, z, torch.tensor([[W, H]]))[0].tolist() == [True, False, False]


# ---------------------------------------------------------------- moved and mirrored worlds


@pytest.mark.parametrize("seed", SEEDS)
def test_moved_camera_sees_moved_points_at_the_same_pixels(seed):
    rng = np.random.default_rng(seed)
    cam = make_camera(rng)
    pts = points_in_view(rng, cam.T_world_cam)
    T_new_world = random_pose(rng)  # any rigid transform
    uv, z = cam.project(pts)
    uv_new, z_new = cam.moved(T_new_world).project(pts @ T_new_world[:3, :3].T + T_new_world[:3, 3])
    np.testing.assert_allclose(uv_new, uv, atol=1e-8)
    np.testing.assert_allclose(z_new, z, atol=1e-10)


@pytest.mark.parametrize("seed", SEEDS)
def test_mirrored_camera_sees_the_mirrored_world_in_the_flipped_image(seed):
    """A world point mirrored in y = 0 lands at u' = W - 1 - u, same v and depth, and the pose stays rigid."""
    rng = np.random.default_rng(seed)
    cam = Camera(K0 + np.array([[0, 1.5, 0], [0, 0, 0], [0, 0, 0]]), W, H, random_pose(rng))  # with skew
    pts = points_in_view(rng, cam.T_world_cam)
    mirrored = cam.mirrored_y()
    uv, z = cam.project(pts)
    uv_m, z_m = mirrored.project(pts * np.array([1.0, -1.0, 1.0]))
    np.testing.assert_allclose(uv_m[:, 0], W - 1 - uv[:, 0], atol=1e-8)
    np.testing.assert_allclose(uv_m[:, 1], uv[:, 1], atol=1e-8)
    np.testing.assert_allclose(z_m, z, atol=1e-10)
    assert np.linalg.det(mirrored.T_world_cam[:3, :3]) == pytest.approx(1.0)
    with pytest.raises(CameraError, match="distortion"):
        make_camera(rng, "5").mirrored_y()


BOX_MIN, BOX_MAX = np.array([-0.3, -0.4, 0.0]), np.array([0.3, 0.4, 0.3])
BOX_CORNERS = np.array([[x, y, z] for x in (-0.3, 0.3) for y in (-0.4, 0.4) for z in (0.0, 0.3)])


def _box_camera(hfov_deg: float, distance_m: float, width: int = 640, height: int = 480) -> Camera:
    K = intrinsics_from_fov(width, height, hfov_deg, width / 2, height / 2)
    eye = np.array([-distance_m, 0.1, 0.6 * distance_m])
    return Camera(K, width, height, look_at(eye, np.array([0.0, 0.0, 0.1])))


@pytest.mark.parametrize("seed", SEEDS)
def test_cropped_camera_sees_every_point_shifted_by_the_window(seed):
    rng = np.random.default_rng(seed)
    cam = _box_camera(70.0, 1.2)
    x0, y0 = int(rng.integers(0, 200)), int(rng.integers(0, 150))
    crop = cam.cropped(x0, y0, 300, 200)
    points = rng.uniform(BOX_MIN, BOX_MAX, (50, 3))
    np.testing.assert_allclose(crop.project(points)[0], cam.project(points)[0] - [x0, y0], atol=1e-9)
    assert (crop.width, crop.height) == (300, 200) and np.array_equal(crop.T_world_cam, cam.T_world_cam)
    with pytest.raises(CameraError, match="distortion"):
        Camera(K0, W, H, cam.T_world_cam, DISTORTIONS["5"]).cropped(0, 0, 10, 10)


@pytest.mark.parametrize(("hfov_deg", "distance_m"), [(100.0, 0.9), (60.0, 2.0), (40.0, 2.6)])
def test_workspace_window_holds_the_box_at_the_models_aspect(hfov_deg, distance_m):
    cam = _box_camera(hfov_deg, distance_m)
    x0, y0, w, h = workspace_window(cam, BOX_MIN, BOX_MAX, 16 / 9)
    uv = cam.project(BOX_CORNERS)[0]
    assert 0 <= x0 and 0 <= y0 and x0 + w <= cam.width and y0 + h <= cam.height
    assert np.all(uv >= [x0, y0]) and np.all(uv <= [x0 + w, y0 + h])  # all of the box's image
    assert w < cam.width and abs(w / h - 16 / 9) < 0.02  # smaller than the image, at the aspect asked
    assert w * h < 2.5 * np.prod(np.ptp(uv, axis=0))  # and not much larger than the box's image


def test_workspace_window_leaves_views_that_frame_the_box_whole_and_zooms_at_most_max_zoom():
    assert workspace_window(_box_camera(60.0, 0.3), BOX_MIN, BOX_MAX, 16 / 9) is None  # the box overflows the image
    K = intrinsics_from_fov(W, H, 60.0, W / 2, H / 2)
    inside = Camera(K, W, H, look_at(np.array([0.0, 0.0, 0.15]), np.array([1.0, 0.0, 0.15])))
    assert workspace_window(inside, BOX_MIN, BOX_MAX, 16 / 9) is None  # part of the box behind the camera
    away = Camera(K, W, H, look_at(np.array([-1.0, 0.0, 0.3]), np.array([-2.0, 0.0, 0.3])))
    assert workspace_window(away, BOX_MIN, BOX_MAX, 16 / 9) is None  # all of it
    far = _box_camera(60.0, 30.0)
    x0, y0, w, h = workspace_window(far, BOX_MIN, BOX_MAX, 16 / 9, max_zoom=4.0)
    assert (w, h) == (W // 4, H // 4)


def _arc_cameras(count: int, radius: float = 0.8, span_deg: float = 60.0) -> list[Camera]:
    """`count` cameras on a horizontal arc around the origin, evenly spaced over span_deg, all looking at it."""
    angles = np.deg2rad(np.linspace(-span_deg / 2, span_deg / 2, count))
    eyes = np.stack([-radius * np.cos(angles), radius * np.sin(angles), np.full(count, 0.5)], axis=1)
    return [Camera(K0, W, H, look_at(eye, np.zeros(3))) for eye in eyes]


def test_most_spread_views_keeps_the_ends_of_an_arc_and_then_halves_the_gaps():
    cameras = _arc_cameras(9)
    assert most_spread_views(cameras, np.zeros(3), 2) == [0, 8]
    assert most_spread_views(cameras, np.zeros(3), 3) == [0, 4, 8]
    assert most_spread_views(cameras, np.zeros(3), 5) == [0, 2, 4, 6, 8]
    # the order the cameras come in does not change which are kept
    order = np.random.default_rng(0).permutation(9)
    kept = most_spread_views([cameras[i] for i in order], np.zeros(3), 3)
    assert sorted(int(order[i]) for i in kept) == [0, 4, 8]


def test_most_spread_views_counts_the_viewing_direction_of_cameras_at_one_place():
    """Cameras that pan about one centre (no parallax) are told apart by where they look."""
    eye = np.array([-0.8, 0.0, 0.5])
    targets = [np.array([0.0, y, 0.0]) for y in (-0.3, -0.1, 0.0, 0.1, 0.3)]
    cameras = [Camera(K0, W, H, look_at(eye, t)) for t in targets]
    assert most_spread_views(cameras, np.zeros(3), 3) == [0, 2, 4]


def test_most_spread_views_keeps_every_view_when_there_are_few_and_never_repeats_one():
    cameras = _arc_cameras(3)
    assert most_spread_views(cameras, np.zeros(3), 4) == [0, 1, 2]
    same = [cameras[0]] * 5
    assert most_spread_views(same, np.zeros(3), 3) == [0, 1, 2]
    assert most_spread_views(cameras, np.zeros(3), 1) == [0]
    with pytest.raises(ValueError, match="count"):
        most_spread_views(cameras, np.zeros(3), 0)


def test_the_last_row_of_K_is_0_0_1_up_to_float_rounding_and_then_exactly():
    K = K0.copy()
    K[2] = [1e-15, 0.0, 1.0 + 1e-15]
    np.testing.assert_array_equal(validate_intrinsics(K, W, H)[2], [0.0, 0.0, 1.0])
    assert K[2, 0] == 1e-15  # the caller's matrix is left as it was
    K[2] = [1e-9, 0.0, 1.000001]
    with pytest.raises(CameraError, match=r"must have the form"):
        validate_intrinsics(K, W, H)
