"""The bad-input matrix over real HTTP: each malformed request gets its documented 4xx naming the field, the server
stays ready, and nothing a client sends ever reaches the 500 path."""

from __future__ import annotations

import base64
import copy
import json
import re
import socket
import struct
import time
import zlib

import httpx
import numpy as np
import pytest
from service_fixtures import STRICT_LIMITS, TEST_API_KEY, ServerProcess, json_view, synthetic_view

from occupancy.limits import EngineLimits
from occupancy_service.errors import MAX_LISTED_PROBLEMS
from occupancy_service.schemas import JSON_MAX_ARRAYS, JSON_MAX_COLONS, JSON_MAX_COMMAS

AUTH = {"Authorization": f"Bearer {TEST_API_KEY}"}
PNG, CAM = synthetic_view(64, 36, seed=1)
NAN = float("nan")


def base_request() -> dict:
    return {
        "views": [json_view(PNG, copy.deepcopy(CAM))],
        "frame_id": "world",
        "outputs": {"voxels": {"voxel_size": 0.05, "encoding": ["state_u8"]}, "points": [[0.0, 0.0, 0.1]]},
    }


def _gif() -> bytes:
    return b"GIF89a" + b"\x01\x00\x01\x00\x00\x00\x00" + b"\x00" * 20


def _png_header_only(w: int, h: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))


def _jpeg(w: int, h: int) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.full((h, w, 3), 128, np.uint8))
    return buf.tobytes()


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def arr(a: np.ndarray) -> dict:
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": b64(a.tobytes())}


def _mut(fn):
    def make():
        r = base_request()
        fn(r)
        return r

    return make


def _set(path: str, value):
    """Mutation setting a dotted path ('views.0.K.0.0') to value."""

    def fn(r):
        *head, last = path.split(".")
        node = r
        for k in head:
            node = node[int(k)] if k.isdigit() else node[k]
        node[int(last) if last.isdigit() else last] = value

    return _mut(fn)


def _del(path: str):
    def fn(r):
        *head, last = path.split(".")
        node = r
        for k in head:
            node = node[int(k)] if k.isdigit() else node[k]
        del node[int(last) if last.isdigit() else last]

    return _mut(fn)


def _scaled_pose(s):
    T = np.asarray(CAM["T_world_cam"])
    T[:3, :3] *= s
    return T.tolist()


def _reflected_pose():
    T = np.asarray(CAM["T_world_cam"])
    T[:3, 0] *= -1
    return T.tolist()


def _bottom_row_pose():
    T = np.asarray(CAM["T_world_cam"])
    T[3] = [0, 0, 0.5, 1]
    return T.tolist()


def _both_poses(r):
    r["views"][0]["T_cam_world"] = np.linalg.inv(np.asarray(CAM["T_world_cam"])).tolist()


def _depth_cam(**over):
    d = {k: CAM[k] for k in ("K", "width", "height", "T_world_cam")}
    d.update(over)
    return d


def _two_views_second_bad(r):
    v = copy.deepcopy(r["views"][0])
    v["T_world_cam"] = _scaled_pose(1.1)
    r["views"].append(v)


# (id, request builder or raw (content, content_type), status, field regex)
CASES = [
    ("not_json", (b"{not json", "application/json"), 422, r"^body$"),
    ("empty_body", (b"", "application/json"), 422, r"^body$"),
    ("json_array", (b"[1, 2]", "application/json"), 422, r"^body$"),
    ("deeply_nested", (b"[" * 5000 + b"]" * 5000, "application/json"), 422, r"^body$"),
    ("missing_views", _del("views"), 422, r"^views$"),
    ("zero_views", _set("views", []), 422, r"^views$"),
    ("nine_views", _mut(lambda r: r.update(views=r["views"] * 9)), 422, r"^views$"),
    ("view_not_object", _set("views.0", 5), 422, r"^views\[0\]$"),
    ("missing_image", _del("views.0.image"), 422, r"^views\[0\]\.image$"),
    ("empty_image", _set("views.0.image", ""), 422, r"^views\[0\]\.image$"),
    ("bad_base64", _set("views.0.image", "!!!not base64!!!"), 422, r"^views\[0\]\.image$"),
    ("not_an_image", _set("views.0.image", b64(b"hello world, not a picture")), 422, r"^views\[0\]\.image$"),
    ("gif_image", _set("views.0.image", b64(_gif())), 422, r"^views\[0\]\.image$"),
    ("truncated_png", _set("views.0.image", b64(PNG[: len(PNG) // 2])), 422, r"^views\[0\]\.image$"),
    ("png_header_only", _set("views.0.image", b64(_png_header_only(64, 36))), 422, r"^views\[0\]\.image$"),
    ("image_size_mismatch", _set("views.0.width", 65), 422, r"^views\[0\]\.image$"),
    ("jpeg_size_mismatch", _set("views.0.image", b64(_jpeg(32, 36))), 422, r"^views\[0\]\.image$"),
    (
        "image_pixels_over_limit",  # a real 400 x 300 PNG, its size declared truthfully: only the pixel limit fails
        _mut(
            lambda r: r["views"][0].update(
                image=json_view(synthetic_view(400, 300)[0], {})["image"], width=400, height=300
            )
        ),
        422,
        r"^views\[0\]\.image$",
    ),
    ("K_two_rows", _set("views.0.K", CAM["K"][:2]), 422, r"^views\[0\]\.K$"),
    ("K_short_row", _set("views.0.K.0", [1.0, 2.0]), 422, r"^views\[0\]\.K\[0\]$"),
    ("K_nan", _set("views.0.K.0.0", NAN), 422, r"^views\[0\]\.K\[0\]\[0\]$"),
    ("K_inf", _set("views.0.K.1.1", float("inf")), 422, r"^views\[0\]\.K\[1\]\[1\]$"),
    ("K_string", _set("views.0.K.0.2", "32"), 422, r"^views\[0\]\.K\[0\]\[2\]$"),
    ("focal_zero", _set("views.0.K.0.0", 0.0), 422, r"^views\[0\]\.K$"),
    ("focal_negative", _set("views.0.K.1.1", -10.0), 422, r"^views\[0\]\.K$"),
    ("K_bad_bottom_row", _set("views.0.K.2", [0.0, 0.1, 1.0]), 422, r"^views\[0\]\.K$"),
    ("width_zero", _set("views.0.width", 0), 422, r"^views\[0\]\.width$"),
    ("width_float", _set("views.0.width", 64.5), 422, r"^views\[0\]\.width$"),
    ("height_string", _set("views.0.height", "36"), 422, r"^views\[0\]\.height$"),
    ("both_poses", _mut(_both_poses), 422, r"^views\[0\]\.T_world_cam$"),
    ("neither_pose", _del("views.0.T_world_cam"), 422, r"^views\[0\]\.T_world_cam$"),
    ("pose_scaled", _set("views.0.T_world_cam", _scaled_pose(2.0)), 422, r"^views\[0\]\.T_world_cam$"),
    ("pose_reflection", _set("views.0.T_world_cam", _reflected_pose()), 422, r"^views\[0\]\.T_world_cam$"),
    ("pose_bottom_row", _set("views.0.T_world_cam", _bottom_row_pose()), 422, r"^views\[0\]\.T_world_cam$"),
    ("pose_3x4", _set("views.0.T_world_cam", CAM["T_world_cam"][:3]), 422, r"^views\[0\]\.T_world_cam$"),
    ("pose_nan", _set("views.0.T_world_cam.0.3", NAN), 422, r"^views\[0\]\.T_world_cam\[0\]\[3\]$"),
    (
        "T_cam_world_not_rigid",
        _mut(lambda r: r["views"][0].update(T_cam_world=_scaled_pose(0.5), T_world_cam=None)),
        422,
        r"^views\[0\]\.T_cam_world$",
    ),
    ("second_view_bad", _mut(_two_views_second_bad), 422, r"^views\[1\]\.T_world_cam$"),
    ("distortion_3", _set("views.0.distortion", [0.1, 0.0, 0.0]), 422, r"^views\[0\]\.distortion$"),
    ("distortion_6", _set("views.0.distortion", [0.1, 0.0, 0.0, 0.0, 0.0, 0.0]), 422, r"^views\[0\]\.distortion$"),
    ("unknown_field", _set("views.0.extrinsics", CAM["T_world_cam"]), 422, r"^views\[0\]\.extrinsics$"),
    ("wrong_frame", _set("frame_id", "base_link"), 422, r"^frame_id$"),
    ("outputs_not_object", _set("outputs", [1]), 422, r"^outputs$"),
    (
        "unknown_encoding",
        _set("outputs.voxels.encoding", ["state_u8", "sdf_f32"]),
        422,
        r"^outputs\.voxels\.encoding\[1\]$",
    ),
    ("empty_encoding", _set("outputs.voxels.encoding", []), 422, r"^outputs\.voxels\.encoding$"),
    ("voxel_size_zero", _set("outputs.voxels.voxel_size", 0.0), 422, r"^outputs\.voxels\.voxel_size$"),
    ("voxel_size_tiny", _set("outputs.voxels.voxel_size", 0.001), 422, r"^outputs\.voxels\.voxel_size$"),
    ("voxels_over_limit", _set("outputs.voxels.voxel_size", 0.01), 422, r"^outputs\.voxels\.voxel_size$"),
    ("bounds_outside", _set("outputs.voxels.bounds_min", [-2.0, 0.0, 0.0]), 422, r"^outputs\.voxels\.bounds_min$"),
    (
        "bounds_inverted",
        _mut(lambda r: r["outputs"]["voxels"].update(bounds_min=[0.1, 0.1, 0.1], bounds_max=[0.0, 0.2, 0.2])),
        422,
        r"^outputs\.voxels\.bounds_max$",
    ),
    ("bounds_two_numbers", _set("outputs.voxels.bounds_min", [0.0, 0.0]), 422, r"^outputs\.voxels\.bounds_min$"),
    ("threshold_zero", _set("outputs.voxels.threshold", 0.0), 422, r"^outputs\.voxels\.threshold$"),
    (
        "pose_sigma_denormal",
        _set("pose_refinement", {"position_sigma_m": 5e-324}),
        422,
        r"^pose_refinement\.position_sigma_m$",
    ),
    (
        "pose_rotation_sigma_tiny",
        _set("pose_refinement", {"rotation_sigma_deg": 1e-9}),
        422,
        r"^pose_refinement\.rotation_sigma_deg$",
    ),
    ("threshold_above_one", _set("outputs.voxels.threshold", 1.5), 422, r"^outputs\.voxels\.threshold$"),
    ("points_n_by_2", _set("outputs.points", [[0.0, 0.0]]), 422, r"^outputs\.points\[0\]$"),
    ("points_string", _set("outputs.points", "0,0,0"), 422, r"^outputs\.points$"),
    ("points_nan_nested", _set("outputs.points", [[0.0, NAN, 0.0]]), 422, r"^outputs\.points\[0\]\[1\]$"),
    ("points_array_shape", _set("outputs.points", arr(np.zeros((4, 2), np.float32))), 422, r"^outputs\.points\.shape$"),
    ("points_array_1d", _set("outputs.points", arr(np.zeros(6, np.float32))), 422, r"^outputs\.points\.shape$"),
    (
        "points_array_dtype",
        _set("outputs.points", {"dtype": "float128", "shape": [1, 3], "data": b64(bytes(48))}),
        422,
        r"^outputs\.points\.dtype$",
    ),
    ("points_array_bool", _set("outputs.points", arr(np.zeros((1, 3), bool))), 422, r"^outputs\.points\.dtype$"),
    (
        "points_array_base64",
        _set("outputs.points", {"dtype": "float32", "shape": [1, 3], "data": "@@@"}),
        422,
        r"^outputs\.points\.data$",
    ),
    (
        "points_array_length",
        _set("outputs.points", {"dtype": "float32", "shape": [2, 3], "data": b64(bytes(12))}),
        422,
        r"^outputs\.points\.data$",
    ),
    (
        "points_array_negative_shape",
        _set("outputs.points", {"dtype": "float32", "shape": [-1, 3], "data": b64(bytes(12))}),
        422,
        r"^outputs\.points\.shape\[0\]$",
    ),
    (
        "points_array_nan",
        _set("outputs.points", arr(np.array([[0.0, np.nan, 0.0]], np.float32))),
        422,
        r"^outputs\.points$",
    ),
    (
        "points_over_limit",
        _set("outputs.points", arr(np.zeros((STRICT_LIMITS["--max-points"] + 1, 3), np.float32))),
        422,
        r"^outputs\.points$",
    ),
    (
        "depth_over_limit",
        _set("outputs.depth", [_depth_cam(width=200, height=200, K=[[100, 0, 100], [0, 100, 100], [0, 0, 1]])]),
        422,
        r"^outputs\.depth$",
    ),
    (
        "depth_both_poses",
        _set("outputs.depth", [_depth_cam(T_cam_world=CAM["T_world_cam"])]),
        422,
        r"^outputs\.depth\[0\]\.T_world_cam$",
    ),
    (
        "depth_focal_zero",
        _set("outputs.depth", [_depth_cam(K=[[0, 0, 32], [0, 50, 18], [0, 0, 1]])]),
        422,
        r"^outputs\.depth\[0\]\.K$",
    ),
    ("depth_not_list", _set("outputs.depth", {"K": CAM["K"]}), 422, r"^outputs\.depth$"),
    ("mesh_not_bool", _set("outputs.mesh", "yes"), 422, r"^outputs\.mesh$"),
    ("mesh_over_voxel_limit", _set("outputs.mesh", True), 422, r"^outputs\.mesh$"),
    ("unsupported_content_type", ("views=1", "application/x-www-form-urlencoded"), 415, r"^Content-Type$"),
    ("text_plain", ("{}", "text/plain"), 415, r"^Content-Type$"),
    ("no_content_type", (b"{}", None), 415, r"^Content-Type$"),
    ("body_over_limit", (b"x" * (STRICT_LIMITS["--max-body-bytes"] + 10), "application/json"), 413, r"^body$"),
]


def _send(url: str, case) -> httpx.Response:
    builder = case[1]
    headers = dict(AUTH)
    if isinstance(builder, tuple):
        content, ctype = builder
        if ctype:
            headers["Content-Type"] = ctype
        return httpx.post(url + "/occupancy", content=content, headers=headers, timeout=60)
    headers["Content-Type"] = "application/json"
    return httpx.post(url + "/occupancy", content=json.dumps(builder()), headers=headers, timeout=60)


def _check_error(r: httpx.Response, status: int, field_re: str) -> None:
    assert r.status_code == status, r.text[:500]
    body = r.json()
    assert body["request_id"] == r.headers["x-request-id"]
    fields = [d["field"] for d in body["detail"]]
    assert any(re.search(field_re, f) for f in fields), body
    assert all(d["problem"] for d in body["detail"])


def test_base_request_is_valid(strict_server):
    r = httpx.post(strict_server.url + "/occupancy", json=base_request(), headers=AUTH, timeout=60)
    assert r.status_code == 200, r.text[:1000]
    assert r.json()["voxels"]["grid"]["shape"] == [12, 16, 6]


def test_matrix_is_big_enough():
    assert len(CASES) >= 40
    assert len({c[0] for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input(strict_server, case):
    r = _send(strict_server.url, case)
    _check_error(r, case[2], case[3])
    assert httpx.get(strict_server.url + "/readyz", timeout=10).status_code == 200


# ---- multipart


def _multipart(url: str, request: dict | str | None, files: dict, data: dict | None = None) -> httpx.Response:
    form = dict(data or {})
    if request is not None:
        form["request"] = request if isinstance(request, str) else json.dumps(request)
    return httpx.post(url + "/occupancy", data=form, files=files, headers=AUTH, timeout=60)


def _mp_request() -> dict:
    r = base_request()
    del r["views"][0]["image"]
    return r


MULTIPART_CASES = [
    ("mp_missing_image", lambda: (_mp_request(), {"notes": ("n.txt", b"", "text/plain")}), r"^image_0$"),
    ("mp_bad_request_json", lambda: ("{nope", {"image_0": ("a.png", PNG, "image/png")}), r"^request$"),
    ("mp_missing_request", lambda: (None, {"image_0": ("a.png", PNG, "image/png")}), r"^request$"),
    (
        "mp_extra_part",
        lambda: (_mp_request(), {"image_0": ("a.png", PNG, "image/png"), "image_1": ("b.png", PNG, "image/png")}),
        r"^image_1$",
    ),
    ("mp_image_in_json", lambda: (base_request(), {"image_0": ("a.png", PNG, "image/png")}), r"^views\[0\]\.image$"),
    ("mp_bad_image", lambda: (_mp_request(), {"image_0": ("a.png", b"garbage", "image/png")}), r"^image_0$"),
    (
        "mp_bad_pose",
        lambda: (
            {**_mp_request(), "views": [{**_mp_request()["views"][0], "T_world_cam": _scaled_pose(3)}]},
            {"image_0": ("a.png", PNG, "image/png")},
        ),
        r"^views\[0\]\.T_world_cam$",
    ),
]


def test_multipart_valid(strict_server):
    r = _multipart(strict_server.url, _mp_request(), {"image_0": ("a.png", PNG, "image/png")})
    assert r.status_code == 200, r.text[:1000]


@pytest.mark.parametrize("case", MULTIPART_CASES, ids=[c[0] for c in MULTIPART_CASES])
def test_bad_multipart(strict_server, case):
    request, files = case[1]()
    r = _multipart(strict_server.url, request, files)
    _check_error(r, 422, case[2])


def test_multipart_image_as_text_field(strict_server):
    r = httpx.post(
        strict_server.url + "/occupancy",
        data={"request": json.dumps(_mp_request()), "image_0": "abc"},
        files={"dummy": ("x", b"", "application/octet-stream")},
        headers=AUTH,
        timeout=60,
    )
    _check_error(r, 422, r"^image_0$")


def test_malformed_multipart(strict_server):
    headers = {**AUTH, "Content-Type": "multipart/form-data; boundary=XYZ"}
    r = httpx.post(strict_server.url + "/occupancy", content=b"--XYZ\r\nnonsense", headers=headers, timeout=60)
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["field"] in ("body", "request")


# ---- body size while streaming (no Content-Length: chunked)


def _raw_http(port: int, head: bytes, chunks, read_timeout: float = 30) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=read_timeout) as s:
        s.sendall(head)
        try:
            for c in chunks:
                s.sendall(c)
        except (BrokenPipeError, ConnectionResetError):
            pass
        data = b""
        try:
            while True:
                block = s.recv(65536)
                if not block:
                    break
                data += block
                if b"\r\n\r\n" in data and b'"request_id"' in data:
                    break
        except (ConnectionResetError, TimeoutError):
            pass
    return data


@pytest.fixture(scope="module")
def roomy_server(service_logs):
    """The default limits with a 40 MiB body: room for bodies beyond the JSON structure limits."""
    server = ServerProcess(service_logs, ["--max-body-bytes", str(40 * 1024 * 1024)], name="roomy").start()
    yield server
    server.stop()


def _post_json_text(url: str, body: str) -> httpx.Response:
    return httpx.post(url, content=body.encode(), headers={"Content-Type": "application/json"}, timeout=120)


@pytest.mark.parametrize("where", ["points", "encoding", "keys", "scene_query"])
def test_bodies_with_more_arrays_or_values_than_the_limits_allow_are_refused_before_parsing(roomy_server, where):
    """A body of tiny nested points or a long flat list costs the JSON parser far more than its bytes suggest (the
    whole list is built before its length rule runs), and so do unknown keys (an error each); the server counts
    arrays, commas and colons first."""
    if where == "encoding":  # one flat list of more values than a request may hold
        what, outputs = "commas", '"voxels": {"encoding": [' + ",".join(["0"] * (JSON_MAX_COMMAS + 2)) + "]}"
    elif where == "keys":  # more keys than a request may hold, all of them unknown
        what, outputs = "colons", ", ".join(f'"k{i}": 1' for i in range(JSON_MAX_COLONS + 1))
    else:  # more nested points than two point lists and the spheres may hold
        what, outputs = "JSON arrays", '"points": [' + ",".join(["[0,0,0]"] * (JSON_MAX_ARRAYS + 1)) + "]"
    view = json.dumps(base_request()["views"][0])
    url, body = roomy_server.url + "/occupancy", '{"views": [' + view + '], "outputs": {' + outputs + "}}"
    if where == "scene_query":
        created = httpx.post(roomy_server.url + "/scenes", json={"views": base_request()["views"]}, timeout=60)
        assert created.status_code in (200, 201), created.text[:500]
        url, body = f"{roomy_server.url}/scenes/{created.json()['scene_id']}/query", '{"outputs": {' + outputs + "}}"
    r = _post_json_text(url, body)
    assert r.status_code == 422, r.text[:500]
    (detail,) = r.json()["detail"]
    assert detail["field"] == "body" and what in detail["problem"] and "over the limit" in detail["problem"]


def test_a_body_within_the_structure_limits_gets_the_schemas_own_error(roomy_server):
    points = '"points": [' + ",".join(["[0,0,0]"] * (EngineLimits.max_points + 1)) + "]"
    body = '{"views": [' + json.dumps(base_request()["views"][0]) + '], "outputs": {' + points + "}}"
    r = _post_json_text(roomy_server.url + "/occupancy", body)
    assert r.status_code == 422, r.text[:500]
    assert [d["field"] for d in r.json()["detail"]] == ["outputs.points"]


@pytest.mark.parametrize("where", ["points", "keys"])
def test_the_answer_to_many_bad_values_lists_the_first_problems_and_counts_the_rest(roomy_server, where):
    """A million points of strings (three errors each, had every one been listed: a 255 MB answer after 34 s) stop
    at the first bad point; unknown keys are listed up to MAX_LISTED_PROBLEMS, then counted."""
    if where == "points":
        outputs = '"points": [' + ",".join(['["a","a","a"]'] * EngineLimits.max_points) + "]"
    else:
        outputs = ", ".join(f'"k{i}": 1' for i in range(1000))
    body = '{"views": [' + json.dumps(base_request()["views"][0]) + '], "outputs": {' + outputs + "}}"
    r = _post_json_text(roomy_server.url + "/occupancy", body)
    assert r.status_code == 422, r.text[:500]
    detail = r.json()["detail"]
    if where == "points":
        assert [d["field"] for d in detail] == ["outputs.points[0][0]"], detail
    else:
        assert len(detail) == MAX_LISTED_PROBLEMS + 1
        assert [d["field"] for d in detail[:2]] == ["outputs.k0", "outputs.k1"]
        assert detail[-1] == {"field": "body", "problem": f"{1000 - MAX_LISTED_PROBLEMS} more problems not listed"}


def test_body_limit_enforced_while_streaming(strict_server):
    port = strict_server.port
    limit = STRICT_LIMITS["--max-body-bytes"]
    head = (
        f"POST /occupancy HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        f"Authorization: Bearer {TEST_API_KEY}\r\nTransfer-Encoding: chunked\r\n\r\n"
    ).encode()
    block = b"x" * 65536
    chunk = f"{len(block):x}\r\n".encode() + block + b"\r\n"
    n = limit // len(block) + 4  # a little over the limit; the server must answer without waiting for the end
    data = _raw_http(port, head, [chunk] * n)
    assert data.startswith(b"HTTP/1.1 413"), data[:300]
    assert b'"field": "body"' in data or b'"field":"body"' in data
    assert b"\r\nconnection: close\r\n" in data.split(b"\r\n\r\n")[0].lower() + b"\r\n"  # the rest is not read


def _metric(url: str, line: str) -> float:
    found = re.search(rf"^{re.escape(line)} (\S+)$", httpx.get(url + "/metrics", headers=AUTH, timeout=10).text, re.M)
    return float(found.group(1)) if found else 0.0


def test_a_client_that_closes_mid_body_is_counted_as_client_closed_not_as_a_server_error(strict_server):
    closed = 'occupancy_rejected_requests_total{reason="client_closed"}'
    errors = 'occupancy_http_requests_total{route="/occupancy",method="POST",status="500"}'
    before = (_metric(strict_server.url, closed), _metric(strict_server.url, errors))
    head = (
        f"POST /occupancy HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        f"Authorization: Bearer {TEST_API_KEY}\r\nContent-Length: 100000\r\n\r\n"
    ).encode()
    with socket.create_connection(("127.0.0.1", strict_server.port), timeout=10) as s:
        s.sendall(head + b'{"views": [')
    for _ in range(100):  # the server notices when it next reads the body
        if _metric(strict_server.url, closed) > before[0]:
            break
        time.sleep(0.1)
    assert _metric(strict_server.url, closed) == before[0] + 1
    assert _metric(strict_server.url, errors) == before[1]


def test_content_length_checked_before_reading(strict_server):
    head = (
        f"POST /occupancy HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        f"Content-Length: {10**12}\r\n\r\n"
    ).encode()
    data = _raw_http(strict_server.port, head, [b"{"], read_timeout=10)  # the server must not wait for 1 TB
    assert data.startswith(b"HTTP/1.1 413"), data[:300]


# ---- extreme but well-formed numbers: a 200 or a 422, never a 500


def _translated(t):
    T = np.asarray(CAM["T_world_cam"])
    T[:3, 3] = t
    return T.tolist()


def _inverted(T):
    return np.linalg.inv(np.asarray(T)).tolist()


def _depth(**over):
    return {"outputs": {"depth": [_depth_cam(**{"width": 16, "height": 9, **over})]}}


F_1PX = CAM["K"][0][0] / CAM["width"]  # the view's focal length for a 1-pixel-wide image
# (id, request, status, field regex for 422): extreme but well-formed numbers get their exact answer
EXTREME = [
    ("fx_tiny", _set("views.0.K.0.0", 1e-300), 422, r"^views\[0\]\.K$"),
    ("fx_huge", _set("views.0.K.0.0", 1e300), 422, r"^views\[0\]\.K$"),
    ("fx_max", _set("views.0.K.0.0", 1e308), 422, r"^views\[0\]\.K$"),
    ("cx_huge", _set("views.0.K.0.2", 1e308), 422, r"^views\[0\]\.K$"),
    ("cy_huge", _set("views.0.K.1.2", -1e308), 422, r"^views\[0\]\.K$"),
    ("skew_huge", _set("views.0.K.0.1", 1e300), 422, r"^views\[0\]\.K$"),
    ("distortion_huge", _set("views.0.distortion", [1e300, -1e300, 1e10, 1e10, 1e300]), 422, "distortion"),
    ("distortion_8_huge", _set("views.0.distortion", [1e300] * 8), 422, r"^views\[0\]\.distortion$"),
    # k1 = -0.4 folds back at 0.61 of the focal length from the axis, inside the corners of this 65 deg view
    ("distortion_folds", _set("views.0.distortion", [-0.4, 0.0, 0.0, 0.0]), 422, r"^views\[0\]\.distortion$"),
    (
        "depth_distortion_folds",
        _mut(lambda r: r.update(_depth(width=CAM["width"], height=CAM["height"], distortion=[-0.4, 0.0, 0.0, 0.0]))),
        422,
        r"^outputs\.depth\[0\]\.distortion$",
    ),
    (
        "depth_distortion_strong_but_unfolded",  # k2 = 0.2 keeps it monotonic: every pixel has its ray
        _mut(lambda r: r.update(_depth(width=CAM["width"], height=CAM["height"], distortion=[-0.4, 0.2, 0.0, 0.0]))),
        200,
        None,
    ),
    ("translation_huge", _set("views.0.T_world_cam", _translated([1e300, -1e300, 1e300])), 422, "T_world_cam"),
    ("camera_inside_workspace", _set("views.0.T_world_cam", _translated([0.0, 0.0, 0.1])), 200, None),
    (
        "camera_far_given_as_T_cam_world",
        _mut(lambda r: r["views"][0].update(T_world_cam=None, T_cam_world=_inverted(_translated([-20.0, 0.0, 0.55])))),
        422,
        r"^views\[0\]\.T_cam_world$",
    ),
    (
        "depth_far_given_as_T_cam_world",
        _mut(lambda r: r.update(_depth(T_world_cam=None, T_cam_world=_inverted(_translated([-20.0, 0.0, 0.55]))))),
        422,
        r"^outputs\.depth\[0\]\.T_cam_world$",
    ),
    (
        "depth_translation_huge",
        _mut(lambda r: r.update(_depth(T_world_cam=_translated([1e300, 0, 0])))),
        422,
        r"^outputs\.depth\[0\]\.T_world_cam$",
    ),
    (
        "depth_cx_huge",
        _mut(lambda r: r.update(_depth(K=[[10, 0, 1e308], [0, 10, 4], [0, 0, 1]]))),
        422,
        r"^outputs\.depth\[0\]\.K$",
    ),
    (
        "depth_f_max",
        _mut(lambda r: r.update(_depth(K=[[1e308, 1e308, 8], [0, 1e308, 4], [0, 0, 1]]))),
        422,
        r"^outputs\.depth\[0\]\.K$",
    ),
    (
        "depth_distortion_huge",
        _mut(lambda r: r.update(_depth(K=[[1e-10, 0, 8], [0, 1e-10, 4], [0, 0, 1]], distortion=[1e300] * 8))),
        422,
        r"^outputs\.depth\[0\]\.",
    ),
    (
        "depth_1x1_rgb",
        _mut(lambda r: r.update(_depth(width=1, height=1, rgb=True, K=[[F_1PX, 0, 0], [0, F_1PX, 0], [0, 0, 1]]))),
        200,
        None,
    ),
    ("voxel_size_huge", _set("outputs.voxels.voxel_size", 1e300), 422, r"^outputs\.voxels\.voxel_size$"),
    ("threshold_tiny", _set("outputs.voxels.threshold", 1e-300), 422, r"^outputs\.voxels\.threshold$"),
    ("threshold_smallest", _set("outputs.voxels.threshold", 1e-6), 200, None),
    ("points_huge", _set("outputs.points", [[1e308, -1e308, 1e308]]), 422, r"^outputs\.points$"),
    ("points_far", _set("outputs.points", [[0.0, 0.0, 0.1], [0.0, 9.9e5, 0.0]]), 200, None),
    ("points_empty", _set("outputs.points", []), 200, None),
    (
        "subbox_tiny",
        _mut(lambda r: r["outputs"]["voxels"].update(bounds_min=[0, 0, 0], bounds_max=[1e-9] * 3)),
        200,
        None,
    ),
    (
        "subbox_corner",
        _mut(
            lambda r: r["outputs"]["voxels"].update(
                bounds_min=[0.3 - 1e-7, 0.4 - 1e-7, 0.3 - 1e-7], bounds_max=[0.3, 0.4, 0.3], voxel_size=0.002
            )
        ),
        200,
        None,
    ),
    ("name_unicode", _set("views.0.name", "\u0000\ud7ff\U0001f600"), 200, None),
]


@pytest.mark.parametrize("case", EXTREME, ids=[c[0] for c in EXTREME])
def test_extreme_values_get_their_exact_answer(strict_server, case):
    _, build, status, field = case
    r = httpx.post(strict_server.url + "/occupancy", json=build(), headers=AUTH, timeout=120)
    assert r.status_code == status, r.text[:500]
    if field is not None:
        assert re.search(field, r.json()["detail"][0]["field"]), r.text[:500]


def _counter(metrics: str, name: str) -> float:
    m = re.search(rf"^{re.escape(name)} (\S+)$", metrics, re.M)
    return float(m.group(1)) if m else 0.0


def test_rejections_are_counted_by_reason_and_nothing_reached_the_500_path(strict_server):
    """Whatever ran before: one invalid request and one over-limit body each add one to their rejection counter, the
    server stays ready, and no request this server has answered got a 5xx other than 503."""
    url = strict_server.url
    cases = {c[0]: c for c in CASES}
    invalid = 'occupancy_rejected_requests_total{reason="invalid_input"}'
    too_large = 'occupancy_rejected_requests_total{reason="body_too_large"}'
    before = httpx.get(url + "/metrics", headers=AUTH).text
    _check_error(_send(url, cases["zero_views"]), 422, r"^views$")
    _check_error(_send(url, cases["body_over_limit"]), 413, r"^body$")
    after = httpx.get(url + "/metrics", headers=AUTH).text
    assert _counter(after, invalid) == _counter(before, invalid) + 1
    assert _counter(after, too_large) == _counter(before, too_large) + 1
    assert httpx.get(url + "/readyz").status_code == 200
    statuses = re.findall(r'occupancy_http_requests_total\{[^}]*status="(\d+)"[^}]*\} (\S+)', after)
    assert {"422", "413"} <= {s for s, n in statuses if float(n) > 0}, statuses
    assert not [s for s, n in statuses if s.startswith("5") and s != "503" and float(n) > 0], statuses
