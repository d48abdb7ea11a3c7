"""Encode once, query many: POST /scenes, POST /scenes/{id}/query and DELETE /scenes/{id} over real HTTP
(`occupancy serve` in a subprocess with small scene bounds and two API keys): create / query / delete, expiry,
LRU eviction by count and by memory, 404 for unknown, expired and other keys' ids, 422 naming the field, the same
state grid as the equivalent POST /occupancy, and a bounded load of creations beyond the limits."""

from __future__ import annotations

import base64
import copy
import io
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
from service_fixtures import ServerProcess, json_view, synthetic_view

KEY_A, KEY_B = "scene-key-a-0123456789", "scene-key-b-0123456789"
A = {"Authorization": f"Bearer {KEY_A}"}
B = {"Authorization": f"Bearer {KEY_B}"}
TTL_S = 6.0
MAX_SCENES = 3
# one 1-view scene holds 2.00 MB (volume 576 kB, its voxels' colour columns 432 kB, one 384 x 216 float32 RGB view
# 995 kB), a 2-view scene 3.00 MB: three 1-view scenes fit, two 2-view scenes fit, a 2-view pair plus one more does
# not, 8 views never do
MAX_SCENE_BYTES = 6_500_000
PNG, CAM = synthetic_view(64, 36, seed=0)
PNG2, CAM2 = synthetic_view(64, 36, seed=1, eye=(0.0, -0.8, 0.6))


def _array(a: dict) -> np.ndarray:
    return np.frombuffer(base64.b64decode(a["data"]), np.dtype(a["dtype"]).newbyteorder("<")).reshape(a["shape"])


@pytest.fixture(scope="module")
def server(service_logs, tmp_path_factory):
    keys = tmp_path_factory.mktemp("keys") / "keys.txt"
    keys.write_text(f"{KEY_A}\n\n{KEY_B}\n")
    env = {
        "OCCUPANCY_API_KEY_FILE": str(keys),
        "OCCUPANCY_MAX_SCENES": str(MAX_SCENES),
        "OCCUPANCY_MAX_SCENE_MEMORY_BYTES": str(MAX_SCENE_BYTES),
        "OCCUPANCY_SCENE_TTL_S": str(TTL_S),
        "OCCUPANCY_INSTANCE_ID": "scenes-test-1",
        "OCCUPANCY_REQUEST_TIMEOUT_S": "20",
    }
    srv = ServerProcess(service_logs, [], env, name="scenes").start()
    yield srv
    srv.stop()


def views(n: int = 1) -> list[dict]:
    pairs = [(PNG, CAM), (PNG2, CAM2)]
    return [json_view(*copy.deepcopy(pairs[i % 2])) for i in range(n)]


def create(server, n_views: int = 1, headers=A) -> httpx.Response:
    return httpx.post(server.url + "/scenes", json={"views": views(n_views)}, headers=headers, timeout=60)


def created(server, n_views: int = 1, headers=A) -> dict:
    r = create(server, n_views, headers)
    assert r.status_code == 201, r.text
    return r.json()


def query(server, scene_id: str, outputs: dict, headers=A, **kw) -> httpx.Response:
    return httpx.post(
        f"{server.url}/scenes/{scene_id}/query", json={"outputs": outputs}, headers={**headers, **kw}, timeout=60
    )


def gauge(server, name: str) -> float:
    for line in httpx.get(server.url + "/metrics", headers=A, timeout=10).text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    raise AssertionError(f"no {name} in /metrics")


def test_create_query_delete(server):
    r = create(server)
    assert r.status_code == 201, r.text
    body = r.json()
    assert len(body["scene_id"]) == 32 and body["instance"] == "scenes-test-1"
    assert r.headers["x-occupancy-instance"] == "scenes-test-1"
    assert r.headers["location"] == f"/scenes/{body['scene_id']}"
    assert body["ttl_s"] == TTL_S and body["expires_at"].endswith("Z")
    assert 1_500_000 < body["memory_bytes"] < 2_500_000, body["memory_bytes"]
    assert body["timing_ms"]["encoder"] > 0 and len(body["cameras"]) == 1
    sid = body["scene_id"]
    pts = [[0.0, 0.0, 0.05], [0.1, 0.1, 0.1], [1.0, 0.0, 0.0]]
    q = query(server, sid, {"points": pts, "collision": {"spheres": [{"center": [0, 0, 0.05], "radius": 0.02}]}})
    assert q.status_code == 200, q.text
    out = q.json()
    assert out["timing_ms"]["encoder"] == 0.0, "a query must not encode again"
    assert _array(out["points"]["inside"]).tolist() == [True, True, False]
    assert _array(out["collision"]["clearance"]).shape == (1,)
    assert out["cameras"] == body["cameras"]
    npz = query(server, sid, {"points": pts}, Accept="application/x-npz")
    assert npz.status_code == 200 and npz.headers["content-type"].startswith("application/x-npz")
    with np.load(io.BytesIO(npz.content)) as z:
        np.testing.assert_array_equal(z["points_alpha"], _array(out["points"]["alpha"]))
    assert httpx.delete(f"{server.url}/scenes/{sid}", headers=A, timeout=10).status_code == 204
    gone = query(server, sid, {"points": pts})
    assert gone.status_code == 404
    assert "another instance" in gone.json()["detail"][0]["problem"]
    assert gone.json()["detail"][0]["field"] == "scene_id"
    assert httpx.delete(f"{server.url}/scenes/{sid}", headers=A, timeout=10).status_code == 404


def test_multipart_create(server):
    import json

    meta = {"views": [{k: v for k, v in json_view(PNG, copy.deepcopy(CAM)).items() if k != "image"}]}
    files = {"request": (None, json.dumps(meta), "application/json"), "image_0": ("v0.png", PNG, "image/png")}
    r = httpx.post(server.url + "/scenes", files=files, headers=A, timeout=60)
    assert r.status_code == 201, r.text
    assert httpx.delete(f"{server.url}/scenes/{r.json()['scene_id']}", headers=A, timeout=10).status_code == 204


def test_same_state_grid_as_occupancy(server):
    sid = created(server)["scene_id"]
    outputs = {"voxels": {"encoding": ["state_u8", "alpha_f16"]}, "points": [[0.0, 0.0, 0.05], [0.05, -0.1, 0.1]]}
    q = query(server, sid, outputs)
    assert q.status_code == 200, q.text
    ref = httpx.post(server.url + "/occupancy", json={"views": views(1), "outputs": outputs}, headers=A, timeout=60)
    assert ref.status_code == 200, ref.text
    a, b = q.json(), ref.json()
    assert a["voxels"]["grid"] == b["voxels"]["grid"]
    np.testing.assert_array_equal(_array(a["voxels"]["state"]), _array(b["voxels"]["state"]))
    np.testing.assert_array_equal(_array(a["voxels"]["alpha"]), _array(b["voxels"]["alpha"]))
    np.testing.assert_array_equal(_array(a["points"]["alpha"]), _array(b["points"]["alpha"]))
    assert a["cameras"] == b["cameras"]
    httpx.delete(f"{server.url}/scenes/{sid}", headers=A, timeout=10)


def test_bad_input_names_the_field(server):
    r = httpx.post(
        server.url + "/scenes", json={"views": views(1), "outputs": {"points": [[0, 0, 0]]}}, headers=A, timeout=30
    )
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "outputs", r.text
    sid = created(server)["scene_id"]
    cases = [
        ({"voxels": {"voxel_size": 0.0001}}, "outputs.voxels.voxel_size"),
        ({"esdf": {"max_distance": 50}}, "outputs.esdf.max_distance"),
        ({"collision": {"spheres": [{"center": [0, 0, 0], "radius": 0.5}]}}, "outputs.collision.spheres[0].radius"),
        ({"bogus": 1}, "outputs.bogus"),
    ]
    for outputs, field in cases:
        q = query(server, sid, outputs)
        assert q.status_code == 422 and q.json()["detail"][0]["field"] == field, (outputs, q.text)
    r = httpx.post(f"{server.url}/scenes/{sid}/query", json={}, headers=A, timeout=30)
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "outputs", r.text
    r = httpx.post(f"{server.url}/scenes/{sid}/query", content=b"x", headers={**A, "Content-Type": "text/plain"})
    assert r.status_code == 415
    big = create(server, 8)
    assert big.status_code == 422 and big.json()["detail"][0]["field"] == "views", big.text
    assert "max_scene_memory_bytes" in big.json()["detail"][0]["problem"]
    httpx.delete(f"{server.url}/scenes/{sid}", headers=A, timeout=10)


def test_scoped_to_the_key_and_unknown_ids(server):
    sid = created(server, headers=A)["scene_id"]
    for r in (
        query(server, sid, {"points": [[0, 0, 0.1]]}, headers=B),
        httpx.delete(f"{server.url}/scenes/{sid}", headers=B, timeout=10),
        query(server, "0" * 32, {"points": [[0, 0, 0.1]]}),
        query(server, "not-an-id", {"points": [[0, 0, 0.1]]}),
    ):
        assert r.status_code == 404, r.text
    assert httpx.post(f"{server.url}/scenes/{sid}/query", json={"outputs": {}}, timeout=10).status_code == 401
    assert query(server, sid, {"points": [[0, 0, 0.1]]}, headers=A).status_code == 200
    httpx.delete(f"{server.url}/scenes/{sid}", headers=A, timeout=10)


def test_expiry(server):
    """An expired scene answers 404, and the scene gauges stop counting it when it expires, not at the next call."""
    sid = created(server)["scene_id"]
    assert query(server, sid, {"points": [[0, 0, 0.1]]}).status_code == 200
    assert gauge(server, "occupancy_scenes_cached") >= 1 and gauge(server, "occupancy_scene_memory_bytes") > 0
    time.sleep(TTL_S + 0.5)
    assert gauge(server, "occupancy_scenes_cached") == 0 and gauge(server, "occupancy_scene_memory_bytes") == 0
    r = query(server, sid, {"points": [[0, 0, 0.1]]})
    assert r.status_code == 404 and r.json()["detail"][0]["field"] == "scene_id"


def test_lru_eviction_by_count(server):
    ids = [created(server)["scene_id"] for _ in range(MAX_SCENES)]
    assert query(server, ids[0], {"points": [[0, 0, 0.1]]}).status_code == 200  # ids[0] is now the most recent
    new = created(server)["scene_id"]
    assert query(server, ids[1], {"points": [[0, 0, 0.1]]}).status_code == 404  # the least recently used
    for sid in (ids[0], ids[2], new):
        assert query(server, sid, {"points": [[0, 0, 0.1]]}).status_code == 200
    assert gauge(server, "occupancy_scenes_cached") <= MAX_SCENES
    for sid in (ids[0], ids[2], new):
        httpx.delete(f"{server.url}/scenes/{sid}", headers=A, timeout=10)


def test_lru_eviction_by_memory(server):
    first, second = created(server, 2), created(server, 2)
    assert first["memory_bytes"] + second["memory_bytes"] <= MAX_SCENE_BYTES
    third = created(server, 1)
    assert first["memory_bytes"] + second["memory_bytes"] + third["memory_bytes"] > MAX_SCENE_BYTES
    assert query(server, first["scene_id"], {"points": [[0, 0, 0.1]]}).status_code == 404
    for s in (second, third):
        assert query(server, s["scene_id"], {"points": [[0, 0, 0.1]]}).status_code == 200
    assert gauge(server, "occupancy_scene_memory_bytes") <= MAX_SCENE_BYTES
    for s in (second, third):
        httpx.delete(f"{server.url}/scenes/{s['scene_id']}", headers=A, timeout=10)


def test_queries_that_cache_grids_stay_within_the_memory_bound(server):
    """A 1 cm distance field and depth cache grids on the scene; the bound still holds."""
    ids = [created(server)["scene_id"] for _ in range(MAX_SCENES)]
    codes = []
    for sid in ids:
        q = query(server, sid, {"esdf": {"encoding": [], "points": [[0, 0, 0.1]]}, "points": [[0, 0, 0.1]]})
        codes.append(q.status_code)
        assert gauge(server, "occupancy_scene_memory_bytes") <= MAX_SCENE_BYTES
    # the first query's grids (a 1 cm field: ~3 MB) push the others out, least recently used first
    assert codes[0] == 200 and set(codes) <= {200, 404}, codes
    assert query(server, ids[0], {"points": [[0, 0, 0.1]]}).status_code == 200
    for sid in ids:
        httpx.delete(f"{server.url}/scenes/{sid}", headers=A, timeout=10)


def test_load_beyond_the_limits(server):
    """Bounded: 12 creations, 4 at a time, against 3 scenes and 1 + 2 admission tickets. Every answer is 201 or
    503 (at capacity, with Retry-After); memory and count stay within their bounds; evicted ids answer 404."""

    def one(_):
        r = create(server)
        return r.status_code, r.headers.get("retry-after"), r.json()

    with ThreadPoolExecutor(4) as pool:
        answers = list(pool.map(one, range(12)))
    codes = [c for c, _, _ in answers]
    assert set(codes) <= {201, 503}, codes
    assert all(ra is not None for c, ra, _ in answers if c == 503)
    ok = [b["scene_id"] for c, _, b in answers if c == 201]
    assert len(ok) > MAX_SCENES, codes
    assert gauge(server, "occupancy_scenes_cached") <= MAX_SCENES
    assert gauge(server, "occupancy_scene_memory_bytes") <= MAX_SCENE_BYTES
    found = [query(server, sid, {"points": [[0, 0, 0.1]]}).status_code for sid in ok]
    assert set(found) <= {200, 404} and found.count(200) <= MAX_SCENES and found.count(404) >= len(ok) - MAX_SCENES


def test_python_client_scene_handle(server):
    oc = pytest.importorskip("occupancy_client")
    from occupancy_client import OccupancyClient, SceneNotFound, View

    view = View.from_array(
        np.asarray(__import__("PIL.Image").Image.open(io.BytesIO(PNG)).convert("RGB")),
        np.asarray(CAM["K"]),
        T_world_cam=np.asarray(CAM["T_world_cam"]),
    )
    with OccupancyClient(server.url, api_key=KEY_A, timeout=60) as client:
        with client.create_scene(view, upload="multipart") as scene:
            assert scene.ref.instance == "scenes-test-1" and scene.ref.memory_bytes > 0
            field = scene.query(esdf={"encoding": [], "points": [[0.0, 0.0, 0.1]], "voxel_size": 0.02})
            assert field.esdf.at_points.distance.shape == (1,)
            hits = scene.query(collision=np.array([[0.0, 0.0, 0.1, 0.01]]))
            assert hits.collision.clearance.shape == (1,)
            grid = scene.query(voxels="state_u8")
            assert grid.grid.state.shape == (30, 40, 15)
        with pytest.raises(SceneNotFound):
            scene.query(points=[[0.0, 0.0, 0.1]])
    assert oc is not None
