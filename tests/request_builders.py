"""Request builders shared by the service tests and scripts/load_test.py: synthetic posed views, the corpus of
hostile requests (tests/test_service_hostile.py sends all of it, the load test mixes it into good traffic) and
`send`, which delivers any case (JSON, raw bytes, a made-up method, a hand-written socket exchange).

No pytest here, so a script can import it (scripts/load_test.py puts tests/ on sys.path). Each case carries the
status it gets from a server with HOSTILE_SERVER_ARGS / HOSTILE_SERVER_ENV; LIMIT_DEPENDENT names the cases whose
status follows from those limits (elsewhere they may be a legitimate 200), AUTH_CASES those that need a server
with an API key.
"""

from __future__ import annotations

import base64
import copy
import io
import json
import socket
import threading
from typing import NamedTuple
from urllib.parse import urlsplit

import cv2
import httpx
import numpy as np
from PIL import Image

from occupancy_client.protocol import look_at

# ---------------------------------------------------------------- synthetic views (any test)


def png_bytes(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def synthetic_view(width: int = 64, height: int = 36, seed: int = 0, eye=(-0.7, 0.0, 0.55)) -> tuple[bytes, dict]:
    """A noise PNG and a camera dict (K, width, height, T_world_cam) looking at the workspace centre."""
    rgb = np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)
    f = 0.5 * width / np.tan(np.deg2rad(30))
    K = [[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]]
    T = look_at(np.asarray(eye, float), np.array([0.0, 0.0, 0.1]))
    return png_bytes(rgb), {"K": K, "width": width, "height": height, "T_world_cam": T.tolist()}


def json_view(png: bytes, cam: dict) -> dict:
    return {"image": base64.b64encode(png).decode(), **cam}


# ---------------------------------------------------------------- the server the corpus's statuses assume

DEADLINE_S = 6.0  # long enough for the light valid cases on a loaded 2-core machine
MAX_IMAGE_PIXELS = 100_000
MAX_BODY = 2 * 1024 * 1024
MAX_RGB_PIXELS = 10_000
HOSTILE_SERVER_ARGS = [
    *("--concurrency", "1", "--queue", "1", "--request-timeout", str(DEADLINE_S)),
    *("--max-body-bytes", str(MAX_BODY), "--max-image-pixels", str(MAX_IMAGE_PIXELS)),
    *("--max-voxels", "200000", "--max-points", "1000", "--max-depth-pixels", "40000"),
]
HOSTILE_SERVER_ENV = {"OCCUPANCY_MAX_RGB_PIXELS": str(MAX_RGB_PIXELS)}  # plus OCCUPANCY_API_KEY

PNG, CAM = synthetic_view(64, 36, seed=3)

# ---------------------------------------------------------------- request builders


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def base() -> dict:
    return {
        "views": [json_view(PNG, copy.deepcopy(CAM))],
        "outputs": {"voxels": {"voxel_size": 0.05}, "points": [[0.0, 0.0, 0.1]]},
    }


def with_view(**over) -> dict:
    r = base()
    r["views"][0].update(over)
    return r


def K(fx=None, fy=None, cx=None, cy=None, s=0.0, w=64, h=36) -> list:
    f = CAM["K"][0][0]
    return [
        [f if fx is None else fx, s, w / 2 if cx is None else cx],
        [0, f if fy is None else fy, h / 2 if cy is None else cy],
        [0, 0, 1],
    ]


def pose_at(eye, target=(0.0, 0.0, 0.1)) -> list:
    return look_at(np.asarray(eye, float), np.asarray(target, float)).tolist()


def translated(t) -> list:
    T = np.asarray(CAM["T_world_cam"])
    T[:3, 3] = t
    return T.tolist()


def depth(**over) -> dict:
    d = {"K": K(w=32, h=18, fx=CAM["K"][0][0] / 2, fy=CAM["K"][0][0] / 2), "width": 32, "height": 18}
    d["T_world_cam"] = CAM["T_world_cam"]
    d.update(over)
    r = base()
    r["outputs"] = {"depth": [d]}
    return r


def voxels(**over) -> dict:
    r = base()
    r["outputs"] = {"voxels": over}
    return r


def with_outputs(**outputs) -> dict:
    r = base()
    r["outputs"] = outputs
    return r


def jpeg_bytes(rgb: np.ndarray, **save) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, "JPEG", **save)
    return buf.getvalue()


def exif_rotated_jpeg(width: int, height: int) -> bytes:
    exif = Image.Exif()
    exif[0x0112] = 6  # orientation: rotate 90 degrees clockwise to display
    rgb = np.random.default_rng(0).integers(0, 256, (height, width, 3), dtype=np.uint8)
    return jpeg_bytes(rgb, exif=exif.tobytes())


def exif_rotated_png(width: int, height: int) -> bytes:
    """A PNG with an eXIf chunk (orientation 3: rotate 180 degrees to display), which OpenCV would apply."""
    exif = Image.Exif()
    exif[0x0112] = 3
    buf = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 256, (height, width, 3), dtype=np.uint8)).save(
        buf, "PNG", exif=exif.tobytes()
    )
    return buf.getvalue()


def grey_image(fmt: str, width: int, height: int) -> bytes:
    """A single-channel PNG or JPEG of noise."""
    buf = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 256, (height, width), dtype=np.uint8)).save(buf, fmt)
    return buf.getvalue()


def scan_bomb_jpeg(copies: int) -> bytes:
    """A progressive JPEG whose last scan is repeated `copies` times (each scan is decoded over the whole image)."""
    rgb = np.random.default_rng(1).integers(0, 256, (36, 64, 3), dtype=np.uint8)
    data = jpeg_bytes(rgb, progressive=True, quality=90)
    last_scan = data.rindex(b"\xff\xda")
    assert data.endswith(b"\xff\xd9")
    return data[:-2] + data[last_scan:-2] * copies + b"\xff\xd9"


def damaged_jpeg(width: int, height: int) -> bytes:
    """A JPEG whose entropy-coded data has a run of zeroed bytes: libjpeg decodes it with a warning only."""
    y, x = np.mgrid[0:height, 0:width]
    data = jpeg_bytes(np.stack([x * 4 % 256, y * 7 % 256, x * y % 256], axis=-1).astype(np.uint8), quality=95)
    start = data.rindex(b"\xff\xda") + 20
    return data[:start] + bytes(len(data) // 4) + data[start + len(data) // 4 :]


def many_scans_views(count: int, width: int, height: int, scans: int) -> dict:
    """`count` views, each a flat grey progressive JPEG of width x height with `scans` scans (its last one repeated:
    a few bytes each, every one decoded over the whole image)."""
    data = jpeg_bytes(np.full((height, width, 3), 128, np.uint8), progressive=True, quality=90)
    last_scan = data.rindex(b"\xff\xda")
    data = data[:-2] + data[last_scan:-2] * (scans - data.count(b"\xff\xda")) + b"\xff\xd9"
    r = view_of(data, width, height)
    eyes = [(-0.7, y, 0.55) for y in np.linspace(-0.3, 0.3, count)]
    r["views"] = [
        r["views"][0] | {"T_world_cam": look_at(np.array(eye), np.array([0.0, 0.0, 0.1])).tolist()} for eye in eyes
    ]
    return r


def view_of(image: bytes, width: int, height: int) -> dict:
    f = 0.5 * width / np.tan(np.deg2rad(30))
    r = base()
    r["views"] = [
        {"image": b64(image), "K": K(fx=f, fy=f, w=width, h=height), "width": width, "height": height}
        | {"T_world_cam": CAM["T_world_cam"]}
    ]
    return r


def png_bomb() -> bytes:
    """A real 400 x 300 PNG (over the 100,000-pixel limit, size declared truthfully) of a few hundred bytes."""
    return png_bytes(np.zeros((300, 400, 3), np.uint8))


def raw(content: bytes, content_type: str = "application/json", headers: dict | None = None):
    return ("raw", content, content_type, headers or {})


def method(name: str, path: str = "/occupancy"):
    return ("method", name, path)


def socket_case(kind: str):
    return ("socket", kind)


# (id, request, expected status, field regex for 4xx)
CASES = [
    # absurd intrinsics of a source view
    ("src_fx_zero", with_view(K=K(fx=0.0)), 422, r"^views\[0\]\.K$"),
    ("src_K_last_row_off", with_view(K=K()[:2] + [[1e-9, 0.0, 1.000001]]), 422, r"^views\[0\]\.K$"),
    ("src_fx_negative", with_view(K=K(fx=-50.0)), 422, r"^views\[0\]\.K$"),
    ("src_fx_1e-30", with_view(K=K(fx=1e-30)), 422, r"^views\[0\]\.K$"),
    ("src_fx_1e30", with_view(K=K(fx=1e30)), 422, r"^views\[0\]\.K$"),
    ("src_fy_1e30", with_view(K=K(fy=1e30)), 422, r"^views\[0\]\.K$"),
    ("src_fov_over_179", with_view(K=K(fx=0.2)), 422, r"^views\[0\]\.K$"),
    ("src_fov_under_1", with_view(K=K(fx=4000.0)), 422, r"^views\[0\]\.K$"),
    ("src_cx_1e200", with_view(K=K(cx=1e200)), 422, r"^views\[0\]\.K$"),
    ("src_cy_minus_1e200", with_view(K=K(cy=-1e200)), 422, r"^views\[0\]\.K$"),
    ("src_cx_past_margin", with_view(K=K(cx=64 * 3.2)), 422, r"^views\[0\]\.K$"),
    ("src_skew_huge", with_view(K=K(s=1e10)), 422, r"^views\[0\]\.K$"),
    ("src_K_bottom_row", with_view(K=[[50, 0, 32], [0, 50, 18], [0, 1, 1]]), 422, r"^views\[0\]\.K$"),
    ("src_K_not_3x3", with_view(K=[[50, 0, 32], [0, 50, 18]]), 422, r"^views\[0\]\.K$"),
    ("src_K_nan_literal", raw(json.dumps(with_view(K=K(fx=float("nan")))).encode()), 422, r"^views\[0\]\.K"),
    ("src_K_inf_literal", raw(json.dumps(base()).replace('"width": 64', '"width": 1e999').encode()), 422, "width"),
    ("src_distortion_huge", with_view(distortion=[1e10, 0, 0, 0]), 422, r"^views\[0\]\.distortion$"),
    ("src_distortion_tangential", with_view(distortion=[0.1, 0, 5.0, 0]), 422, r"^views\[0\]\.distortion$"),
    ("src_distortion_3", with_view(distortion=[0.1, 0, 0]), 422, r"^views\[0\]\.distortion$"),
    ("src_width_zero", with_view(width=0), 422, r"^views\[0\]\.width$"),
    ("src_height_huge", with_view(height=10**9), 422, r"^views\[0\]\.height$"),
    # poses
    ("src_pose_1e150", with_view(T_world_cam=translated([1e150, 0, 0])), 422, r"^views\[0\]\.T_world_cam$"),
    ("src_pose_20m", with_view(T_world_cam=translated([20.0, 0, 0.5])), 422, r"^views\[0\]\.T_world_cam$"),
    ("src_pose_scaled", with_view(T_world_cam=(np.asarray(CAM["T_world_cam"]) * 1.1).tolist()), 422, "T_world_cam"),
    ("src_both_poses", with_view(T_cam_world=np.linalg.inv(CAM["T_world_cam"]).tolist()), 422, "T_world_cam"),
    # depth cameras
    (
        "depth_cx_cy_1e200_in_box",
        depth(K=K(cx=1e200, cy=1e200, w=32, h=18), T_world_cam=pose_at((0.0, 0.0, 0.15), (0.2, 0.0, 0.1))),
        422,
        r"^outputs\.depth\[0\]\.K$",
    ),
    ("depth_fx_1e-30", depth(K=K(fx=1e-30, w=32, h=18)), 422, r"^outputs\.depth\[0\]\.K$"),
    ("depth_fx_1e30", depth(K=K(fx=1e30, w=32, h=18)), 422, r"^outputs\.depth\[0\]\.K$"),
    ("depth_cx_1e200_outside", depth(K=K(cx=1e200, w=32, h=18)), 422, r"^outputs\.depth\[0\]\.K$"),
    ("depth_pose_1e150", depth(T_world_cam=translated([0, 1e150, 0])), 422, r"^outputs\.depth\[0\]\.T_world_cam$"),
    ("depth_pixels_over", depth(width=400, height=200, K=K(w=400, h=200, fx=300, fy=300)), 422, r"^outputs\.depth$"),
    (
        "depth_rgb_over",
        depth(width=320, height=125, K=K(w=320, h=125, fx=250, fy=250), rgb=True),
        422,
        r"^outputs\.depth$",
    ),
    ("depth_17_cameras", with_outputs(depth=[depth()["outputs"]["depth"][0]] * 17), 422, r"^outputs\.depth$"),
    ("depth_inside_box_ok", depth(T_world_cam=pose_at((0.0, 0.0, 0.15), (0.2, 0.0, 0.1))), 200, None),
    # grids
    ("voxels_one_voxel", voxels(bounds_min=[0, 0, 0], bounds_max=[0.01, 0.01, 0.01], voxel_size=0.01), 200, None),
    ("voxels_1e9", voxels(voxel_size=0.0005), 422, r"^outputs\.voxels\.voxel_size$"),
    (  # a 0.2 m sub-box at 0.2 mm: 1000^3 voxels
        "voxels_subbox_1e9",
        voxels(bounds_min=[-0.1, -0.1, 0.05], bounds_max=[0.1, 0.1, 0.25], voxel_size=0.0002),
        422,
        r"^outputs\.voxels\.voxel_size$",
    ),
    ("voxels_over_limit", voxels(voxel_size=0.004), 422, r"^outputs\.voxels\.voxel_size$"),
    ("voxels_size_zero", voxels(voxel_size=0.0), 422, r"^outputs\.voxels\.voxel_size$"),
    ("voxels_outside", voxels(bounds_min=[-5, 0, 0], bounds_max=[0.1, 0.1, 0.1]), 422, "bounds_min"),
    ("voxels_inverted", voxels(bounds_min=[0.1, 0.1, 0.1], bounds_max=[0, 0, 0]), 422, "bounds_max"),
    ("voxels_threshold_zero", voxels(threshold=0.0), 422, "threshold"),
    ("voxels_bad_encoding", voxels(encoding=["jpeg"]), 422, "encoding"),
    # query points
    ("points_over_limit", with_outputs(points=[[0.0, 0.0, 0.1]] * 1001), 422, r"^outputs\.points$"),
    (
        "points_shape_lies",
        with_outputs(points={"dtype": "float32", "shape": [2**31, 3], "data": b64(b"\0" * 12)}),
        422,
        r"^outputs\.points\.data$",
    ),
    (
        "points_shape_wraps_around",  # 2**64 elements: an int64 product would be 0
        with_outputs(points={"dtype": "float32", "shape": [2**31, 2**31, 4], "data": ""}),
        422,
        r"^outputs\.points\.data$",
    ),
    (
        "points_rank_8",
        with_outputs(points={"dtype": "float32", "shape": [1] * 8, "data": b64(b"\0" * 4)}),
        422,
        r"^outputs\.points",
    ),
    ("points_row_of_4", with_outputs(points=[[0, 0, 0, 0]]), 422, r"^outputs\.points"),
    ("points_far_away", with_outputs(points=[[1e300, -1e300, 1e300]]), 422, r"^outputs\.points$"),
    ("points_far_within_the_bound_ok", with_outputs(points=[[9e5, 0, 0], [0, 0, 0.1]]), 200, None),
    # images
    ("image_bad_base64", with_view(image="@@@@"), 422, r"^views\[0\]\.image$"),
    ("image_garbage", with_view(image=b64(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)), 422, r"^views\[0\]\.image$"),
    ("image_truncated_png", with_view(image=b64(PNG[:60])), 422, r"^views\[0\]\.image$"),
    ("image_size_mismatch", with_view(width=63, K=K(w=63)), 422, r"^views\[0\]\.image$"),
    ("image_over_pixel_limit", view_of(png_bomb(), 400, 300), 422, r"^views\[0\]\.image$"),
    ("image_jpeg_scan_bomb", view_of(scan_bomb_jpeg(400), 64, 36), 422, r"^views\[0\]\.image$"),
    ("image_jpeg_damaged", view_of(damaged_jpeg(64, 36), 64, 36), 422, r"^views\[0\]\.image$"),
    # 8 images at the pixel limit, 63 scans each: each within its own limits, together 5x the decode work allowed
    ("images_decode_work", many_scans_views(8, 400, 250, 63), 422, r"^views$"),
    ("image_jpeg_exif_rotated_ok", view_of(exif_rotated_jpeg(64, 36), 64, 36), 200, None),
    ("image_jpeg_exif_square_ok", view_of(exif_rotated_jpeg(40, 40), 40, 40), 200, None),
    ("image_png_exif_rotated_ok", view_of(exif_rotated_png(64, 36), 64, 36), 200, None),
    ("image_png_grey", view_of(grey_image("PNG", 64, 36), 64, 36), 422, r"^views\[0\]\.image$"),
    ("image_jpeg_grey", view_of(grey_image("JPEG", 64, 36), 64, 36), 422, r"^views\[0\]\.image$"),
    ("image_gif", with_view(image=b64(b"GIF89a" + b"\0" * 30)), 422, r"^views\[0\]\.image$"),
    # request shape
    ("no_views", with_outputs() | {"views": []}, 422, r"^views$"),
    ("nine_views", base() | {"views": base()["views"] * 9}, 422, r"^views$"),
    ("unknown_field", base() | {"outptus": {}}, 422, r"outptus"),
    ("wrong_frame", base() | {"frame_id": "base_link"}, 422, r"^frame_id$"),
    ("frame_id_control_characters", base() | {"frame_id": "base\nlink\x00"}, 422, r"^frame_id$"),
    ("name_too_long", with_view(name="x" * 201), 422, r"^views\[0\]\.name$"),
    ("deeply_nested", raw(b'{"views": ' + b"[" * 20000 + b"]" * 20000 + b"}"), 422, r"^body$"),
    ("not_json", raw(b"{nope"), 422, r"^body$"),
    ("empty_json", raw(b""), 422, r"^body$"),
    ("wrong_content_type", raw(b"{}", "text/plain"), 415, r"^Content-Type$"),
    ("content_length_not_a_number", socket_case("bad_length"), 400, None),  # h11 refuses it before the app
    ("content_length_over_limit", socket_case("over_length"), 413, r"^body$"),
    # auth
    ("no_key", ("auth", None), 401, r"^Authorization$"),
    ("wrong_key", ("auth", "Bearer not-the-key"), 401, r"^Authorization$"),
    ("empty_bearer", ("auth", "Bearer"), 401, r"^Authorization$"),
    ("basic_scheme", ("auth", "Basic dXNlcjpwYXNz"), 401, r"^Authorization$"),
    # methods
    ("method_FOO", method("FOO"), 405, r"^path$"),
    ("method_BAR_healthz", method("BAR", "/healthz"), 405, r"^path$"),
    ("method_PUT", method("PUT"), 405, r"^path$"),
    ("unknown_path", method("GET", "/admin"), 404, r"^path$"),
    # transport
    ("slow_body", socket_case("slow"), 408, r"^body$"),
    ("truncated_body", socket_case("truncated"), 408, r"^body$"),
    ("chunked_over_limit", socket_case("chunked_over"), 413, r"^body$"),  # sends past `max_body` given to send()
]

# statuses that hold only under the HOSTILE_SERVER_* limits (a server with its default limits may answer 200)
LIMIT_DEPENDENT = frozenset(
    {
        "depth_pixels_over",
        "depth_rgb_over",
        "voxels_over_limit",
        "points_over_limit",
        "image_over_pixel_limit",
        "images_decode_work",
    }
)
AUTH_CASES = frozenset(name for name, request, _, _ in CASES if isinstance(request, tuple) and request[0] == "auth")


# ---------------------------------------------------------------- sending


class Answer(NamedTuple):
    status: int
    headers: dict[str, str]  # lower-case names
    payload: dict


def _answer(r: httpx.Response) -> Answer:
    try:
        payload = r.json()
    except ValueError:
        payload = {"text": r.text[:1000]}
    return Answer(r.status_code, {k.lower(): v for k, v in r.headers.items()}, payload)


def send(
    url: str,
    request,
    *,
    api_key: str | None = None,
    timeout: float = DEADLINE_S + 30,
    max_body: int = MAX_BODY,
    client: httpx.Client | None = None,
) -> Answer:
    """POST one case (a dict or a tuple built above) to `url`/occupancy. `api_key` goes with every case but the auth
    ones; `max_body` is the server's body limit (what chunked_over_limit sends past). Raises httpx.TimeoutException or
    socket.timeout (TimeoutError) past `timeout`."""
    auth = {"Authorization": f"Bearer {api_key}"} if api_key else {}
    http = client if client is not None else httpx
    target = url + "/occupancy"
    if isinstance(request, dict):
        return _answer(http.post(target, json=request, headers=auth, timeout=timeout))
    kind = request[0]
    if kind == "raw":
        _, content, content_type, headers = request
        headers = {**auth, "Content-Type": content_type, **headers}
        return _answer(http.post(target, content=content, headers=headers, timeout=timeout))
    if kind == "auth":
        headers = {} if request[1] is None else {"Authorization": request[1]}
        return _answer(http.post(target, json=base(), headers=headers, timeout=timeout))
    if kind == "method":
        return _answer(http.request(request[1], url + request[2], headers=auth, timeout=timeout))
    port = urlsplit(url).port
    return socket_request(port, request[1], api_key=api_key, timeout=timeout, max_body=max_body)


def socket_request(
    port: int, kind: str, *, api_key: str | None, timeout: float = DEADLINE_S + 10, max_body: int = MAX_BODY
) -> Answer:
    """A hand-written POST /occupancy to 127.0.0.1:`port`: `slow` (one body byte every 0.2 s), `truncated` (half the
    body, then silence), `bad_length` / `over_length` (Content-Length `12abc` / 10^12), `chunked_over` (chunks past
    `max_body`). Reads the answer up to its Content-Length (or the connection's end, or a reset once the answer's head
    is in)."""
    body = json.dumps(base()).encode()
    head = {
        "chunked_over": "Transfer-Encoding: chunked\r\n",
        "bad_length": "Content-Length: 12abc\r\n",
        "over_length": f"Content-Length: {10**12}\r\n",
    }.get(kind, f"Content-Length: {len(body)}\r\n")
    auth = f"Authorization: Bearer {api_key}\r\n" if api_key else ""
    head = (
        f"POST /occupancy HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n{auth}{head}\r\n"
    ).encode()
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        s.sendall(head)
        stop = threading.Event()

        def drip():
            try:
                if kind == "slow":  # one byte every 0.2 s: the whole body would take minutes
                    for i in range(len(body)):
                        if stop.wait(0.2):
                            return
                        s.sendall(body[i : i + 1])
                elif kind in ("truncated", "bad_length", "over_length"):
                    s.sendall(body[: len(body) // 2])
                else:
                    block = b"x" * 65536
                    for _ in range(max_body // len(block) + 4):
                        if stop.is_set():
                            return
                        s.sendall(f"{len(block):x}\r\n".encode() + block + b"\r\n")
            except OSError:
                pass

        sender = threading.Thread(target=drip, daemon=True)
        sender.start()
        data = b""
        try:
            while True:
                if b"\r\n\r\n" in data:
                    head_bytes, rest = data.split(b"\r\n\r\n", 1)
                    length = [
                        line.split(b":", 1)[1].strip()
                        for line in head_bytes.split(b"\r\n")[1:]
                        if line.lower().startswith(b"content-length:")
                    ]
                    if length and len(rest) >= int(length[0]):
                        break
                try:
                    block = s.recv(65536)
                except ConnectionResetError:
                    # the server answered and closed while the sender was still sending: its kernel resets the
                    # connection when those bytes arrive, which ends an answer read up to the connection's end
                    if b"\r\n\r\n" not in data:
                        raise
                    break
                if not block:
                    break
                data += block
        finally:
            stop.set()
    if not data:
        raise ConnectionError(f"{kind}: the server closed the connection without an answer")
    head_bytes, _, payload = data.partition(b"\r\n\r\n")
    lines = head_bytes.decode("latin-1").split("\r\n")
    status = int(lines[0].split(" ", 2)[1])
    headers = {k.strip().lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
    try:
        parsed = json.loads(payload)
    except ValueError:
        parsed = {"text": payload.decode(errors="replace")}
    return Answer(status, headers, parsed)
