"""What goes over the wire (request JSON / multipart, headers) and how both response variants decode."""

from __future__ import annotations

import asyncio
import base64
import json

import httpx
import numpy as np
import pytest
from client_fakes import CENTRE, EYE, K, Recorder, parse_request

from occupancy_client import AsyncOccupancyClient, Camera, OccupancyClient, View, Voxels, invert_pose, look_at

cv2 = pytest.importorskip("cv2")


def _json(req: httpx.Request) -> dict:
    assert req.headers["content-type"] == "application/json"
    return json.loads(req.content)


def test_request_json_shape(make_client, recorder, view, rgb):
    client = make_client(recorder)
    depth_cam = Camera(K=K, width=48, height=27, T_cam_world=invert_pose(look_at(EYE, CENTRE)), rgb=True)
    pts = np.array([[0.0, 0.0, 0.05], [0.1, 0.2, 0.1]], np.float32)
    client.occupancy(
        [view],
        voxels=Voxels(
            encoding=("state_u8", "alpha_f16"),
            voxel_size=0.02,
            threshold=0.4,
            bounds_min=(-0.3, -0.4, 0.0),
            bounds_max=(0.3, 0.4, 0.3),
        ),
        depth=[depth_cam],
        points=pts,
        mesh=True,
        response_format="json",
        upload="json",
        request_id="my-id-1",
    )
    (req,) = recorder.requests
    assert req.method == "POST" and req.url.path == "/occupancy"
    assert req.headers["accept"] == "application/json" and req.headers["x-request-id"] == "my-id-1"
    assert "authorization" not in req.headers
    body = _json(req)
    assert set(body) == {"views", "frame_id", "outputs"} and body["frame_id"] == "world"
    (v,) = body["views"]
    assert set(v) == {"image", "K", "width", "height", "T_world_cam", "name"}
    assert v["K"] == K.tolist() and (v["width"], v["height"]) == (48, 27)
    np.testing.assert_allclose(v["T_world_cam"], look_at(EYE, CENTRE))
    png = base64.b64decode(v["image"], validate=True)
    decoded = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.array_equal(decoded, rgb)
    out = body["outputs"]
    assert out["voxels"] == {
        "encoding": ["state_u8", "alpha_f16"],
        "voxel_size": 0.02,
        "threshold": 0.4,
        "bounds_min": [-0.3, -0.4, 0.0],
        "bounds_max": [0.3, 0.4, 0.3],
    }
    (d,) = out["depth"]
    assert d["rgb"] is True and "T_cam_world" in d and "T_world_cam" not in d
    assert out["points"]["dtype"] == "float32" and out["points"]["shape"] == [2, 3]
    assert np.array_equal(np.frombuffer(base64.b64decode(out["points"]["data"]), "<f4").reshape(2, 3), pts)
    assert out["mesh"] is True


def test_json_response_decodes(make_client, recorder, view):
    client = make_client(recorder)
    r = client.occupancy(
        view, voxels="all", depth=[view], points=[[0.2, 0, 0], [5, 0, 0]], mesh=True, response_format="json"
    )
    assert r.format == "json" and r.request_id == recorder.requests[0].headers["x-request-id"]
    g = r.grid
    assert g.shape == (6, 5, 4) and g.state.dtype == np.uint8 and g.alpha.dtype == np.float16
    assert g.visibility.dtype == np.uint8 and g.state.shape == g.shape
    flat = np.arange(120)
    assert np.array_equal(g.state.reshape(-1) == 1, flat % 7 == 0)  # C-order (x, y, z) survives the trip
    assert g.frame_id == "world" and g.threshold == 0.5
    d = r.depth[0]
    assert d.depth.dtype == np.float32 and d.depth.shape == (27, 48) and np.isnan(d.depth[0, 0]) and d.depth[1, 1] == 1
    np.testing.assert_allclose(r.alpha_at_points, [0.2, 5])
    assert r.points_inside.tolist() == [True, False]
    assert r.mesh_ply.startswith(b"ply\n")
    np.testing.assert_allclose(r.camera_centers, [EYE])
    assert r.cameras[0].name == "cam0" and r.cameras[0].pose_given == "T_world_cam"
    assert r.timing_ms["total"] == 1.5 and r.model["name"] == "fake"


def test_npz_is_used_for_grids_and_decodes_the_same(make_client, recorder, view):
    client = make_client(recorder)
    kw = dict(
        voxels=Voxels(encoding=("state_u8", "alpha_f16", "visibility_u8", "occupied_points")),
        depth=[Camera(K=K, width=48, height=27, T_world_cam=np.eye(4), rgb=True)],
        points=[[0.1, 0, 0]],
        mesh=True,
    )
    a = client.occupancy(view, **kw)  # auto: a grid is requested -> npz
    b = client.occupancy(view, **kw, response_format="json")
    assert recorder.requests[0].headers["accept"] == "application/x-npz"
    assert recorder.requests[1].headers["accept"] == "application/json"
    assert a.format == "npz" and b.format == "json"
    for name in ("state", "alpha", "visibility", "points"):
        x, y = getattr(a.grid, name), getattr(b.grid, name)
        assert x.dtype == y.dtype and np.array_equal(x, y)
    np.testing.assert_array_equal(a.grid.origin, b.grid.origin)
    assert a.grid.voxel_size == b.grid.voxel_size and a.grid.shape == b.grid.shape
    np.testing.assert_array_equal(a.depth[0].depth, b.depth[0].depth)
    np.testing.assert_array_equal(a.depth[0].rgb, b.depth[0].rgb)
    assert a.mesh_ply == b.mesh_ply and a.alpha_at_points.tolist() == b.alpha_at_points.tolist()
    np.testing.assert_allclose(a.grid.occupied_points(), b.grid.occupied_points())


def test_auto_response_format_rule(make_client, recorder, view):
    client = make_client(recorder)
    client.occupancy(view, voxels=None, points=[[0, 0, 0.1]])  # no grid, no depth: JSON
    client.occupancy(view, voxels=None, depth=[view])  # depth maps: npz
    client.occupancy(view)  # default grid: npz
    assert [r.headers["accept"] for r in recorder.requests] == [
        "application/json",
        "application/x-npz",
        "application/x-npz",
    ]
    body = json.loads(recorder.requests[0].content)
    assert "voxels" not in body["outputs"] and body["outputs"]["mesh"] is False


def test_multipart_upload(make_client, recorder, rgb):
    client = make_client(recorder, multipart_threshold=1)  # any image: multipart
    jpeg = cv2.imencode(".jpg", rgb)[1].tobytes()
    views = [
        View.from_array(rgb, K, T_world_cam=look_at(EYE, CENTRE)),
        View.from_bytes(jpeg, K, T_cam_world=invert_pose(look_at(EYE, CENTRE)), distortion=[0.1, 0, 0, 0]),
    ]
    r = client.occupancy(views, voxels=None, points=[[0, 0, 0.1]])
    (req,) = recorder.requests
    assert req.headers["content-type"].startswith("multipart/form-data; boundary=")
    meta, images = parse_request(req)
    assert all("image" not in v for v in meta["views"])
    assert images == [views[0].image, jpeg]
    assert meta["views"][1]["distortion"] == [0.1, 0, 0, 0] and "T_cam_world" in meta["views"][1]
    np.testing.assert_allclose(r.camera_centers, [EYE, EYE], atol=1e-12)
    assert r.cameras[1].pose_given == "T_cam_world"


def test_auto_upload_switches_to_multipart_by_size(make_client, recorder, view):
    make_client(recorder, multipart_threshold=len(view.image) + 1).occupancy(view, voxels=None)
    make_client(recorder, multipart_threshold=len(view.image)).occupancy(view, voxels=None)
    assert recorder.requests[0].headers["content-type"] == "application/json"
    assert recorder.requests[1].headers["content-type"].startswith("multipart/form-data")


def test_api_key_is_a_bearer_token(make_client, recorder, view):
    client = make_client(recorder, api_key="s3cret")
    client.occupancy(view, voxels=None)
    assert recorder.requests[0].headers["authorization"] == "Bearer s3cret"


def test_grid_helpers(make_client, recorder, view):
    g = (
        make_client(recorder)
        .occupancy(view, voxels=Voxels(encoding=("state_u8", "visibility_u8"), voxel_size=0.1))
        .grid
    )
    centres = g.index_to_world([[0, 0, 0], [5, 4, 3]])
    np.testing.assert_allclose(centres, [[-0.25, -0.35, 0.05], [0.25, 0.05, 0.35]])
    idx, inside = g.world_to_index(np.vstack([centres, [[10.0, 0, 0]]]))
    assert idx[:2].tolist() == [[0, 0, 0], [5, 4, 3]] and inside.tolist() == [True, True, False]
    np.testing.assert_allclose(g.bounds_max, [0.3, 0.1, 0.4])
    assert np.array_equal(g.inferred, (g.state == 1) & (g.visibility == 0))
    pts = g.occupied_points()
    assert len(pts) == int((g.state == 1).sum())
    np.testing.assert_allclose(g.world_to_index(pts)[0], np.argwhere(g.state == 1))
    assert g.centers().shape == (6, 5, 4, 3)


def test_client_side_validation(make_client, recorder, view):
    client = make_client(recorder)
    with pytest.raises(TypeError, match="must be a View"):
        client.occupancy([{"image": "..."}])
    with pytest.raises(ValueError, match="at least one"):
        client.occupancy([])
    with pytest.raises(ValueError, match="unknown voxel encoding 'alpha'"):
        client.occupancy(view, voxels="alpha")
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        client.occupancy(view, points=[1, 2, 3])
    assert recorder.requests == []


def test_async_client_same_wire_format(view):
    rec = Recorder()

    async def go():
        async with AsyncOccupancyClient("http://test.invalid", transport=httpx.MockTransport(rec)) as client:
            return await client.occupancy(view, voxels="all", points=[[0.1, 0, 0]], request_id="a-1")

    r = asyncio.run(go())
    assert r.format == "npz" and r.request_id == "a-1" and r.grid.visibility is not None
    body = json.loads(rec.requests[0].content)
    assert body["outputs"]["voxels"]["encoding"] == ["state_u8", "alpha_f16", "visibility_u8"]


def test_the_callers_headers_go_with_every_request_but_cannot_replace_the_protocols(view):
    extra = {"X-Trace-Id": "abc123", "accept": "text/html", "X-REQUEST-ID": "not-this", "user-agent": "planner/1"}
    rec = Recorder()
    with OccupancyClient("http://test.invalid", transport=httpx.MockTransport(rec), headers=extra) as client:
        client.occupancy(view, request_id="r-1")

    async def go():
        async with AsyncOccupancyClient("http://test.invalid", transport=httpx.MockTransport(rec), headers=extra) as c:
            await c.occupancy(view, request_id="r-2")

    asyncio.run(go())
    assert [r.headers["x-trace-id"] for r in rec.requests] == ["abc123"] * 2
    assert [r.headers["x-request-id"] for r in rec.requests] == ["r-1", "r-2"]
    for r in rec.requests:  # one value each, in any case the caller wrote it
        assert r.headers.get_list("accept") == ["application/x-npz"]
        assert len(r.headers.get_list("x-request-id")) == 1 and r.headers.get_list("user-agent") == ["planner/1"]


def test_model_ready_and_wait(make_client):
    state = {"ready": 0}

    def handler(req: httpx.Request) -> httpx.Response:
        if req.url.path == "/readyz":
            state["ready"] += 1
            return httpx.Response(200 if state["ready"] >= 3 else 503, json={"status": "warming"})
        assert req.url.path == "/model"
        return httpx.Response(
            200,
            json={
                "name": "m",
                "version": "1",
                "frame_id": "world",
                "workspace": {"bounds_min": [-0.3, -0.4, 0], "bounds_max": [0.3, 0.4, 0.3]},
                "native_voxel_size": 0.02,
                "image": {"width": 384, "height": 216},
                "max_views": 8,
                "limits": {"max_voxels": 2000000},
            },
        )

    client = make_client(handler)
    assert client.ready() is False
    assert client.wait_until_ready(timeout=30, interval=0.25) is True
    assert client.slept == [0.25] and state["ready"] == 3
    m = client.model()
    assert (m.name, m.native_voxel_size, m.bounds_max, m.image_width, m.limits["max_voxels"]) == (
        "m",
        0.02,
        (0.3, 0.4, 0.3),
        384,
        2000000,
    )
