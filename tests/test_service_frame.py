"""The caller's frame over real HTTP: a whole request moved by a random rigid transform (`T_frame_workspace`, poses,
points and sphere centres in the caller's frame) answers the same, transformed: the state grid equal, points,
camera centres, mesh vertices and gradients transformed (1e-6), distances, clearances and depth maps equal (float
tolerance), grids posed by `T_frame_grid`; the same through a cached scene; bad frames get 422 naming the field."""

from __future__ import annotations

import base64
import copy
import io

import httpx
import numpy as np
import pytest
from service_fixtures import json_view, synthetic_view

from occupancy.camera import pose_error
from occupancy_client.protocol import invert_pose

PNG0, CAM0 = synthetic_view(64, 36, seed=0)
PNG1, CAM1 = synthetic_view(64, 36, seed=1, eye=(-0.6, 0.3, 0.6))
POINTS = np.random.default_rng(3).uniform([-0.3, -0.4, 0.0], [0.3, 0.4, 0.3], (50, 3))
SPHERES = np.random.default_rng(4).uniform([-0.3, -0.4, 0.0, 0.0], [0.3, 0.4, 0.3, 0.05], (40, 4))
T = pose_error(np.random.default_rng(5), 0.8, 73.0)  # the workspace's pose in the caller's frame (base_link)
T[:3, 3] += [0.4, -0.1, 0.7]


def _array(a: dict) -> np.ndarray:
    return np.frombuffer(base64.b64decode(a["data"]), np.dtype(a["dtype"]).newbyteorder("<")).reshape(a["shape"])


def _move(p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def world_request() -> dict:
    v1 = json_view(PNG1, copy.deepcopy(CAM1))
    v1["T_cam_world"] = invert_pose(np.asarray(v1.pop("T_world_cam"))).tolist()  # one view by its inverse pose
    depth_cam = {k: v for k, v in CAM0.items()}
    return {
        "views": [json_view(PNG0, copy.deepcopy(CAM0)), v1],
        "outputs": {
            "voxels": {
                "voxel_size": 0.02,
                "encoding": ["state_u8", "alpha_f16", "occupied_points_pc2", "occupied_points"],
            },
            "depth": [depth_cam],
            "points": POINTS.tolist(),
            "mesh": True,
            "esdf": {"voxel_size": 0.02, "points": POINTS.tolist()},
            "collision": {"spheres": [{"center": s[:3].tolist(), "radius": float(s[3])} for s in SPHERES]},
        },
    }


def moved(req: dict) -> dict:
    """The same request in the caller's frame base_link, where the workspace sits at T."""
    out = copy.deepcopy(req)
    out["frame_id"] = "base_link"
    out["T_frame_workspace"] = T.tolist()
    for v in [*out["views"], *out["outputs"]["depth"]]:
        if "T_world_cam" in v:
            v["T_world_cam"] = (T @ np.asarray(v["T_world_cam"])).tolist()
        else:
            v["T_cam_world"] = (np.asarray(v["T_cam_world"]) @ invert_pose(T)).tolist()
    o = out["outputs"]
    o["points"] = _move(POINTS).tolist()
    o["esdf"]["points"] = _move(POINTS).tolist()
    for s in o["collision"]["spheres"]:
        s["center"] = _move(np.asarray(s["center"])).tolist()
    return out


def _ply_vertices(data: str) -> np.ndarray:
    import trimesh

    mesh = trimesh.load(io.BytesIO(base64.b64decode(data)), file_type="ply", process=False)
    return np.asarray(mesh.vertices)


def assert_same_transformed(a: dict, b: dict) -> None:
    """`a` answered in the workspace frame, `b` the same request in base_link."""
    assert b["frame_id"] == "base_link" and np.allclose(b["T_frame_workspace"], T)
    va, vb = a["voxels"], b["voxels"]
    np.testing.assert_array_equal(_array(va["state"]), _array(vb["state"]))
    np.testing.assert_allclose(
        _array(va["alpha"]).astype(np.float32), _array(vb["alpha"]).astype(np.float32), atol=1e-3
    )
    assert va["grid"]["origin"] == vb["grid"]["origin"]
    pose = np.eye(4)
    pose[:3, 3] = va["grid"]["origin"]
    np.testing.assert_allclose(vb["grid"]["T_frame_grid"], T @ pose, atol=1e-12)
    pa, pb = _array(va["occupied_points"]), _array(vb["occupied_points"])
    assert len(pa) > 0 and pa.shape == pb.shape
    np.testing.assert_allclose(pb, _move(pa.astype(np.float64)), atol=1e-6)
    pc = np.dtype({"names": ["x", "y", "z", "alpha"], "formats": ["<f4"] * 4, "offsets": [0, 4, 8, 12]})
    ca = np.frombuffer(base64.b64decode(va["occupied_points_pc2"]["data"]), pc)
    cb = np.frombuffer(base64.b64decode(vb["occupied_points_pc2"]["data"]), pc)
    xyz = lambda c: np.stack([c["x"], c["y"], c["z"]], axis=1).astype(np.float64)  # noqa: E731
    np.testing.assert_allclose(xyz(cb), _move(xyz(ca)), atol=1e-6)
    np.testing.assert_array_equal(ca["alpha"], cb["alpha"])
    da, db = _array(a["depth"][0]["depth"]), _array(b["depth"][0]["depth"])
    np.testing.assert_array_equal(np.isnan(da), np.isnan(db))
    np.testing.assert_allclose(da, db, atol=1e-4, equal_nan=True)
    np.testing.assert_allclose(
        b["depth"][0]["center_world"], _move(np.asarray(a["depth"][0]["center_world"])), atol=1e-9
    )
    for ea, eb in zip(a["cameras"], b["cameras"], strict=True):
        np.testing.assert_allclose(eb["center_world"], _move(np.asarray(ea["center_world"])), atol=1e-9)
        np.testing.assert_allclose(eb["T_world_cam"], T @ np.asarray(ea["T_world_cam"]), atol=1e-9)
    np.testing.assert_allclose(_array(a["points"]["alpha"]), _array(b["points"]["alpha"]), atol=1e-5)
    np.testing.assert_array_equal(_array(a["points"]["inside"]), _array(b["points"]["inside"]))
    ea, eb = a["esdf"], b["esdf"]
    np.testing.assert_array_equal(_array(ea["distance"]), _array(eb["distance"]))
    ga, gb = _array(ea["gradient"]).astype(np.float64), _array(eb["gradient"]).astype(np.float64)
    assert np.abs(ga).max() > 0
    np.testing.assert_allclose(gb, ga @ T[:3, :3].T, atol=1e-6)
    np.testing.assert_allclose(_array(ea["points"]["distance"]), _array(eb["points"]["distance"]), atol=1e-6)
    np.testing.assert_allclose(
        _array(eb["points"]["gradient"]).astype(np.float64),
        _array(ea["points"]["gradient"]).astype(np.float64) @ T[:3, :3].T,
        atol=1e-6,
    )
    np.testing.assert_allclose(_array(a["collision"]["clearance"]), _array(b["collision"]["clearance"]), atol=1e-6)
    np.testing.assert_array_equal(_array(a["collision"]["inside"]), _array(b["collision"]["inside"]))
    ma, mb = _ply_vertices(a["mesh"]["data"]), _ply_vertices(b["mesh"]["data"])
    assert len(ma) > 0 and ma.shape == mb.shape
    np.testing.assert_allclose(mb, _move(ma), atol=1e-6)


@pytest.fixture(scope="module")
def world_answer(service_url) -> dict:
    r = httpx.post(service_url + "/occupancy", json=world_request(), timeout=300)
    assert r.status_code == 200, r.text
    assert r.json()["T_frame_workspace"] is None
    return r.json()


def test_a_moved_request_answers_the_same_transformed(service_url, world_answer):
    r = httpx.post(service_url + "/occupancy", json=moved(world_request()), timeout=300)
    assert r.status_code == 200, r.text
    assert_same_transformed(world_answer, r.json())


def test_a_scene_answers_in_its_frame(service_url, world_answer):
    req = moved(world_request())
    outputs = req.pop("outputs")
    r = httpx.post(service_url + "/scenes", json=req, timeout=300)
    assert r.status_code == 201, r.text
    assert r.json()["frame_id"] == "base_link" and np.allclose(r.json()["T_frame_workspace"], T)
    sid = r.json()["scene_id"]
    q = httpx.post(f"{service_url}/scenes/{sid}/query", json={"outputs": outputs}, timeout=300)
    assert q.status_code == 200, q.text
    assert_same_transformed(world_answer, q.json())
    httpx.delete(f"{service_url}/scenes/{sid}", timeout=30)


def _moved_by(translation) -> np.ndarray:
    moved = np.eye(4)
    moved[:3, 3] = translation
    return moved


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"frame_id": "base_link"}, "frame_id"),  # another frame without the transform
        ({"frame_id": "world", "T_frame_workspace": T.tolist()}, "frame_id"),  # the model's frame, moved
        ({"frame_id": "base_link", "T_frame_workspace": (2 * T).tolist()}, "T_frame_workspace"),  # not rigid
        ({"frame_id": "base_link", "T_frame_workspace": [[1, 0, 0], [0, 1, 0]]}, "T_frame_workspace"),
        ({"frame_id": "utm", "T_frame_workspace": _moved_by([5e5, 5e6, 0.0]).tolist()}, "T_frame_workspace"),  # 5000 km
    ],
)
def test_bad_frames_name_the_field(service_url, change, field):
    req = {"views": [json_view(PNG0, copy.deepcopy(CAM0))], "outputs": {}, **change}
    r = httpx.post(service_url + "/occupancy", json=req, timeout=60)
    assert r.status_code == 422 and r.json()["detail"][0]["field"].startswith(field), r.text
