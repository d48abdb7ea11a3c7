"""End to end over real HTTP: a simulated eval scene through the running server vs the engine in-process."""

from __future__ import annotations

import base64
import io
import json
import os
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from service_fixtures import MODEL_DIR, REPO

from occupancy.data import DataError, Scene, load_split
from occupancy.engine import OccupancyEngine, SourceView, decode_image

HEAD_POSES = (0, 7, 14)


def _scene_from(root: Path) -> Scene:
    split = load_split(root)
    names = split.get("eval") or split.get("train")
    return Scene.load(root / names[0])


@pytest.fixture(scope="module")
def eval_scene(request, tmp_path_factory) -> Scene:
    """An eval scene of the simulated dataset: the `sim_dataset` fixture when the suite has one, else data/sim,
    else two freshly simulated scenes."""
    try:
        ds = request.getfixturevalue("sim_dataset")
    except pytest.FixtureLookupError:
        ds = None
    if isinstance(ds, str | os.PathLike):
        return _scene_from(Path(ds))
    if isinstance(ds, Scene):
        return ds
    local = REPO / "data" / "sim"
    if (local / "split.json").exists():
        try:
            return _scene_from(local)
        except DataError:
            pass
    from occupancy.sim.generate import generate_dataset

    root = tmp_path_factory.mktemp("sim")
    generate_dataset(root, 2, 0, workers=1)
    return _scene_from(root)


def _eye_views(scene: Scene) -> list[str]:
    n = scene.num_head_poses
    poses = HEAD_POSES if n > max(HEAD_POSES) else (0, n // 2, n - 1)
    return [scene.find("eye_left", p)[0] for p in poses]


def _cam_dict(cam) -> dict:
    return {"K": cam.K.tolist(), "width": cam.width, "height": cam.height, "T_world_cam": cam.T_world_cam.tolist()}


@pytest.fixture(scope="module")
def standard(eval_scene):
    """The standard request: 3 eye views, GT grid (full workspace, 1 cm) as state+alpha+visibility, one head-camera
    depth map, 10k query points."""
    scene = eval_scene
    names = _eye_views(scene)
    pngs = [(scene.root / "rgb" / f"{n}.png").read_bytes() for n in names]
    labels, gt_grid = scene.gt_labels()
    depth_cam = scene.camera(scene.find("head_rgbd", 0)[0])
    pts = np.random.default_rng(0).uniform(gt_grid.bounds_min, gt_grid.bounds_max, (10_000, 3)).astype(np.float32)
    pts[:50] += 1.0  # some outside the workspace
    outputs = {
        "voxels": {
            "bounds_min": list(gt_grid.bounds_min),
            "bounds_max": [float(v) for v in gt_grid.extent_max],
            "voxel_size": gt_grid.voxel_size,
            "encoding": ["state_u8", "alpha_f16", "visibility_u8"],
        },
        "depth": [_cam_dict(depth_cam)],
        "points": {"dtype": "float32", "shape": [10_000, 3], "data": base64.b64encode(pts.tobytes()).decode()},
    }
    views = [
        {"image": base64.b64encode(p).decode(), "name": n, **_cam_dict(scene.camera(n))}
        for n, p in zip(names, pngs, strict=True)
    ]
    return {
        "scene": scene,
        "names": names,
        "pngs": pngs,
        "labels": labels,
        "gt_grid": gt_grid,
        "depth_cam": depth_cam,
        "points": pts,
        "body": {"views": views, "frame_id": "world", "outputs": outputs},
    }


def _array(a: dict) -> np.ndarray:
    return np.frombuffer(base64.b64decode(a["data"]), np.dtype(a["dtype"]).newbyteorder("<")).reshape(a["shape"])


def _iou(pred: np.ndarray, gt: np.ndarray) -> float:
    union = np.logical_or(pred, gt).sum()
    return float(np.logical_and(pred, gt).sum() / union) if union else 1.0


@pytest.fixture(scope="module")
def http_answer(service_url, standard):
    with httpx.Client(timeout=300) as client:
        client.post(service_url + "/occupancy", json=standard["body"])  # first request warms caches
        t0 = time.perf_counter()
        r = client.post(service_url + "/occupancy", json=standard["body"], headers={"X-Request-ID": "e2e-standard"})
        latency = time.perf_counter() - t0
    assert r.status_code == 200, r.text[:2000]
    print(f"\nstandard request over HTTP: {1000 * latency:.0f} ms; server timing_ms {r.json()['timing_ms']}")
    return r


@pytest.fixture(scope="module")
def engine_answer(service_url, standard):
    info = httpx.get(service_url + "/model", timeout=30).json()
    eng = OccupancyEngine(
        MODEL_DIR, threads=info["threads"], precision=info["precision"], onnx_precision=info["onnx_precision"]
    )
    views = [
        SourceView(decode_image(p, "x"), standard["scene"].camera(n))
        for n, p in zip(standard["names"], standard["pngs"], strict=True)
    ]
    scene = eng.encode(views)
    g = standard["gt_grid"]
    vox = eng.voxels(
        scene, g.bounds_min, tuple(g.extent_max), g.voxel_size, 0.5, ("state_u8", "alpha_f16", "visibility_u8")
    )
    depth = eng.depth(scene, standard["depth_cam"])
    alpha, inside = eng.query(scene, standard["points"].astype(np.float64))
    return {"voxels": vox, "depth": depth.depth_m, "alpha": alpha, "inside": inside}


def test_grid_geometry_and_echo(http_answer, standard):
    j = http_answer.json()
    g = standard["gt_grid"]
    grid = j["voxels"]["grid"]
    assert grid["axis_order"] == "xyz"
    assert np.allclose(grid["origin"], g.origin)
    assert grid["voxel_size"] == pytest.approx(g.voxel_size)
    assert grid["shape"] == list(standard["labels"].shape)
    assert j["voxels"]["state"]["shape"] == grid["shape"] and j["voxels"]["state"]["dtype"] == "uint8"
    assert j["voxels"]["alpha"]["dtype"] == "float16"
    assert j["frame_id"] == "world"
    assert j["request_id"] == "e2e-standard" == http_answer.headers["x-request-id"]
    scene = standard["scene"]
    for echo, name in zip(j["cameras"], standard["names"], strict=True):
        assert echo["name"] == name and echo["pose_given"] == "T_world_cam"
        assert np.allclose(echo["center_world"], scene.camera(name).center_world)
    for stage in (
        "decode",
        "preprocess",
        "encoder",
        "volume",
        "voxels",
        "visibility",
        "depth",
        "queries",
        "mesh",
        "total",
    ):
        assert stage in j["timing_ms"]
    assert j["timing_ms"]["total"] >= j["timing_ms"]["encoder"] > 0
    assert j["model"]["name"]


def test_iou_vs_engine(http_answer, engine_answer, standard):
    j = http_answer.json()
    gt = standard["labels"] > 0
    state = _array(j["voxels"]["state"])
    http_iou = _iou(state == 1, gt)
    engine_iou = _iou(engine_answer["voxels"].state == 1, gt)
    print(f"\nIoU vs GT: http {http_iou:.4f}, engine in-process {engine_iou:.4f}")
    assert http_iou >= 0.8 * engine_iou - 1e-9
    # the same computation: near-identical arrays (thread scheduling may flip a voxel at the threshold)
    assert np.mean(state == engine_answer["voxels"].state) > 0.999
    alpha = _array(j["voxels"]["alpha"]).astype(np.float32)
    assert np.allclose(alpha, engine_answer["voxels"].alpha.astype(np.float32), atol=2e-3)
    vis = _array(j["voxels"]["visibility"])
    assert np.mean(vis == engine_answer["voxels"].visibility) > 0.999


def test_depth_equals_engine(http_answer, engine_answer, standard):
    d = _array(http_answer.json()["depth"][0]["depth"])
    cam = standard["depth_cam"]
    assert d.shape == (cam.height, cam.width) and d.dtype == np.float32
    ref = engine_answer["depth"]
    assert np.mean(np.isnan(d) == np.isnan(ref)) > 0.999
    both = np.isfinite(d) & np.isfinite(ref)
    assert both.sum() > 100, "the head camera sees the scene's objects"
    assert np.mean(np.abs(d[both] - ref[both]) < 1e-4) > 0.999


def test_query_alpha_equals_engine(http_answer, engine_answer):
    p = http_answer.json()["points"]
    alpha, inside = _array(p["alpha"]), _array(p["inside"])
    assert alpha.shape == (10_000,) and inside.dtype == bool
    assert np.array_equal(inside, engine_answer["inside"])
    assert not inside[:50].any()
    assert np.allclose(alpha, engine_answer["alpha"], atol=1e-4)


def test_npz_answer_matches_json(service_url, standard, http_answer):
    r = httpx.post(
        service_url + "/occupancy", json=standard["body"], headers={"Accept": "application/x-npz"}, timeout=300
    )
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-npz"
    z = np.load(io.BytesIO(r.content))
    assert {
        "voxels_state",
        "voxels_alpha",
        "voxels_visibility",
        "depth_0",
        "points_alpha",
        "points_inside",
        "meta",
    } <= set(z.files)
    meta = json.loads(str(z["meta"]))
    j = http_answer.json()
    assert meta["voxels"]["grid"] == j["voxels"]["grid"] and meta["frame_id"] == "world"
    assert meta["request_id"] == r.headers["x-request-id"]
    assert np.mean(z["voxels_state"] == _array(j["voxels"]["state"])) > 0.999
    assert np.allclose(z["points_alpha"], _array(j["points"]["alpha"]), atol=1e-4)


def test_multipart_matches_json(service_url, standard, http_answer):
    body = json.loads(json.dumps(standard["body"]))
    for v in body["views"]:
        del v["image"]
    files = {
        f"image_{i}": (f"{n}.png", p, "image/png")
        for i, (n, p) in enumerate(zip(standard["names"], standard["pngs"], strict=True))
    }
    r = httpx.post(service_url + "/occupancy", data={"request": json.dumps(body)}, files=files, timeout=300)
    assert r.status_code == 200, r.text[:1000]
    j, ref = r.json(), http_answer.json()
    assert j["voxels"]["grid"] == ref["voxels"]["grid"]
    assert np.mean(_array(j["voxels"]["state"]) == _array(ref["voxels"]["state"])) > 0.999
    assert [c["center_world"] for c in j["cameras"]] == [c["center_world"] for c in ref["cameras"]]


def test_default_outputs_and_t_cam_world(service_url, standard):
    """outputs omitted: state grid of the whole workspace at the native resolution; T_cam_world is understood."""
    body = json.loads(json.dumps(standard["body"]))
    del body["outputs"]
    v = body["views"][0]
    v["T_cam_world"] = np.linalg.inv(np.asarray(v.pop("T_world_cam"))).tolist()
    r = httpx.post(service_url + "/occupancy", json=body, timeout=300)
    assert r.status_code == 200, r.text[:1000]
    j = r.json()
    info = httpx.get(service_url + "/model").json()
    ws = info["workspace"]
    assert j["voxels"]["grid"]["voxel_size"] == pytest.approx(info["native_voxel_size"])
    assert np.allclose(j["voxels"]["grid"]["origin"], ws["bounds_min"])
    extent = np.asarray(j["voxels"]["grid"]["shape"]) * info["native_voxel_size"]
    assert np.allclose(np.asarray(ws["bounds_min"]) + extent, ws["bounds_max"])
    assert set(j["voxels"]) == {"grid", "threshold", "state"}
    assert "depth" not in j or j["depth"] == []
    assert j["cameras"][0]["pose_given"] == "T_cam_world"
    assert np.allclose(j["cameras"][0]["center_world"], standard["scene"].camera(standard["names"][0]).center_world)


def test_mesh_and_rgb(service_url, standard, http_answer):
    """The mesh is a PLY surface around the occupied voxels of the same request's grid, and the rendered colour
    image is an image of the scene (not a constant fill)."""
    trimesh = pytest.importorskip("trimesh")
    from scipy.ndimage import map_coordinates
    from scipy.spatial import cKDTree

    body = json.loads(json.dumps(standard["body"]))
    cam = standard["depth_cam"].resized(80, 60)
    body["outputs"] = {"mesh": True, "depth": [{**_cam_dict(cam), "rgb": True}]}
    r = httpx.post(service_url + "/occupancy", json=body, timeout=300)
    assert r.status_code == 200, r.text[:1000]
    j = r.json()
    ply = base64.b64decode(j["mesh"]["data"])
    assert ply.startswith(b"ply") and len(ply) == j["mesh"]["bytes"]
    mesh = trimesh.load(io.BytesIO(ply), file_type="ply", process=False)
    assert len(mesh.vertices) > 100 and len(mesh.faces) > 100
    g = standard["gt_grid"]
    occupied = g.index_to_world(np.argwhere(_array(http_answer.json()["voxels"]["state"]) == 1))
    distance, _ = cKDTree(occupied).query(mesh.vertices)
    assert np.mean(distance <= 0.02) > 0.99, np.percentile(distance, [50, 99])
    # the faces point out of the objects: a closed surface encloses a positive volume near the occupied voxels',
    # and 5 mm along a face's normal the grid is emptier than 5 mm against it
    voxel = g.voxel_size**3
    assert mesh.is_watertight and 0.5 * len(occupied) * voxel < mesh.volume < 1.5 * len(occupied) * voxel
    alpha = _array(http_answer.json()["voxels"]["alpha"]).astype(np.float32)
    along, against = (
        map_coordinates(
            alpha, ((mesh.triangles_center + s * mesh.face_normals - g.origin) / g.voxel_size - 0.5).T, order=1
        )
        for s in (0.005, -0.005)
    )
    assert np.mean(along < against) > 0.95, (np.median(along), np.median(against))
    rgb = _array(j["depth"][0]["rgb"])
    assert rgb.shape == (60, 80, 3) and rgb.dtype == np.uint8
    assert rgb.reshape(-1, 3).std(0).min() > 5
    assert j["timing_ms"]["mesh"] > 0


def test_more_views_than_the_model_was_trained_with_are_echoed_as_unused(service_url):
    """Six views on an arc around the workspace: the answer is built from the model's scene_views of them (the
    ends of the arc among them), and every view is echoed with whether it was used."""
    from request_builders import json_view, synthetic_view

    info = httpx.get(service_url + "/model", timeout=30).json()
    trained = info["scene_views"]
    count = trained + 2
    angles = np.linspace(-0.6, 0.6, count)
    views = [
        json_view(*synthetic_view(seed=i, eye=(-0.7 * np.cos(a), 0.7 * np.sin(a), 0.55))) for i, a in enumerate(angles)
    ]
    body = {"views": views, "outputs": {"voxels": {"voxel_size": 0.05}}}
    r = httpx.post(service_url + "/occupancy", json=body, timeout=300)
    assert r.status_code == 200, r.text[:1000]
    used = [c["used"] for c in r.json()["cameras"]]
    assert [c["index"] for c in r.json()["cameras"]] == list(range(count))
    assert sum(used) == trained and used[0] and used[-1]
