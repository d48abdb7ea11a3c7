"""Distance fields, sphere collisions and the PointCloud2 / OctoMap encodings over real HTTP (`occupancy serve` in a
subprocess): the answers agree with the state grid the same server returns, both response variants carry the same
arrays, the Python client reads them, and bad input gets 422 naming the field."""

from __future__ import annotations

import base64
import copy
import io
import json
import re

import httpx
import numpy as np
import pytest
from scipy import ndimage
from service_fixtures import STRICT_LIMITS, TEST_API_KEY, json_view, synthetic_view
from test_esdf import occupied_leaf_cells, octomap_states, read_octomap

from occupancy.esdf import signed_distance
from occupancy.grid import WorkspaceGrid

AUTH = {"Authorization": f"Bearer {TEST_API_KEY}"}
PNG, CAM = synthetic_view(64, 36, seed=0)
V = 0.02  # the field's voxel size in these tests (the whole workspace is 30 x 40 x 15 voxels)
CAP = 0.1
NAN = float("nan")


def _array(a: dict) -> np.ndarray:
    return np.frombuffer(base64.b64decode(a["data"]), np.dtype(a["dtype"]).newbyteorder("<")).reshape(a["shape"])


def _grid(g: dict) -> WorkspaceGrid:
    origin = np.asarray(g["origin"])
    return WorkspaceGrid(tuple(origin), tuple(origin + np.asarray(g["shape"]) * g["voxel_size"]), g["voxel_size"])


def _spheres(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    centres = rng.uniform([-0.35, -0.45, -0.05], [0.35, 0.45, 0.35], (n, 3))  # some outside the workspace
    return centres, rng.uniform(0.0, 0.09, n)


def _query_points(grid: WorkspaceGrid) -> np.ndarray:
    rng = np.random.default_rng(1)
    centres = grid.centers()[rng.choice(grid.num_voxels, 200, replace=False)]
    outside = np.array([[0.0, 0.0, -0.05], [0.5, 0.0, 0.1], [0.0, -0.5, 0.1]])
    return np.concatenate([centres, outside]).astype(np.float64)


WORKSPACE = WorkspaceGrid((-0.3, -0.4, 0.0), (0.3, 0.4, 0.3), V)


def standard_body() -> dict:
    centres, radii = _spheres(300)
    pts = _query_points(WORKSPACE)
    return {
        "views": [json_view(PNG, copy.deepcopy(CAM))],
        "outputs": {
            "voxels": {
                "voxel_size": V,
                "encoding": ["state_u8", "alpha_f16", "occupied_points", "occupied_points_pc2", "octomap_bt"],
            },
            "esdf": {
                "voxel_size": V,
                "max_distance": CAP,
                "points": {"dtype": "float64", "shape": list(pts.shape), "data": base64.b64encode(pts).decode()},
            },
            "collision": {
                "spheres": [{"center": c.tolist(), "radius": float(r)} for c, r in zip(centres, radii, strict=True)]
            },
        },
    }


@pytest.fixture(scope="module")
def answers(service_url):
    body = standard_body()
    with httpx.Client(timeout=120) as client:
        r_json = client.post(service_url + "/occupancy", json=body)
        r_npz = client.post(service_url + "/occupancy", json=body, headers={"Accept": "application/x-npz"})
    assert r_json.status_code == 200, r_json.text[:2000]
    assert r_npz.status_code == 200, r_npz.text[:2000]
    with np.load(io.BytesIO(r_npz.content), allow_pickle=False) as z:
        npz = {k: z[k] for k in z.files}
    return body, r_json.json(), npz


def test_esdf_is_the_field_of_the_state_grid(answers):
    _, out, _ = answers
    vox, esdf = out["voxels"], out["esdf"]
    assert esdf["grid"] == vox["grid"] == esdf["occupancy_grid"]  # the whole workspace: nothing to grow into
    assert (esdf["threshold"], esdf["max_distance"], esdf["unknown_as"]) == (0.5, CAP, "occupied")
    state = _array(vox["state"])
    assert (state == 1).any() and (state == 0).any()
    distance, gradient = _array(esdf["distance"]), _array(esdf["gradient"])
    assert distance.dtype == np.float32 and distance.shape == state.shape
    assert gradient.dtype == np.float32 and gradient.shape == (*state.shape, 3)
    expected, expected_gradient = signed_distance(state != 0, V, CAP)  # unknown (255) counts as occupied
    np.testing.assert_allclose(distance, expected, rtol=0, atol=1e-6)
    np.testing.assert_allclose(gradient, expected_gradient, rtol=0, atol=1e-6)
    assert np.all(distance[state != 0] < 0) and np.all(distance[state == 0] > 0)
    norms = np.linalg.norm(gradient, axis=-1)
    np.testing.assert_allclose(norms[np.abs(distance) < CAP], 1.0, atol=1e-5)
    assert out["timing_ms"]["esdf"] > 0 and out["timing_ms"]["collision"] > 0


def test_point_queries_agree_with_the_field(answers):
    body, out, _ = answers
    esdf = out["esdf"]
    grid = _grid(esdf["grid"])
    distance, gradient = _array(esdf["distance"]), _array(esdf["gradient"])
    pts = _array(body["outputs"]["esdf"]["points"])
    d, g, inside = (_array(esdf["points"][k]) for k in ("distance", "gradient", "inside"))
    assert d.shape == (len(pts),) and g.shape == (len(pts), 3) and inside.dtype == bool
    idx, in_grid = grid.world_to_index(pts[:-3])
    assert in_grid.all() and inside[:-3].all() and not inside[-3:].any()
    np.testing.assert_allclose(d[:-3], distance[tuple(idx.T)], rtol=0, atol=1e-6)
    np.testing.assert_allclose(g[:-3], gradient[tuple(idx.T)], rtol=0, atol=1e-6)
    assert np.all(d[-3:] == np.float32(CAP)) and not g[-3:].any()


def test_collision_against_the_same_field(answers):
    body, out, _ = answers
    col, esdf = out["collision"], out["esdf"]
    assert col["grid"] == esdf["grid"] and col["unknown_as"] == "occupied" and col["max_distance"] == CAP
    assert col["grid"]["voxel_size"] == V  # the settings of outputs.esdf, as documented
    spheres = body["outputs"]["collision"]["spheres"]
    centres = np.array([s["center"] for s in spheres])
    radii = np.array([s["radius"] for s in spheres])
    clearance, flag, inside = (_array(col[k]) for k in ("clearance", "flag", "inside"))
    grid = _grid(col["grid"])
    box = np.all((centres >= grid.origin) & (centres <= grid.extent_max), axis=1)
    assert np.array_equal(inside, box) and (~box).any()
    distance = _array(esdf["distance"]).astype(np.float64)
    u = ((centres - grid.origin) / V - 0.5).T
    expected = np.where(box, ndimage.map_coordinates(distance, u, order=1, mode="nearest"), CAP) - radii
    np.testing.assert_allclose(clearance, expected, rtol=0, atol=1e-6)
    clear = np.abs(expected) > 1e-6
    assert np.array_equal(flag[clear], expected[clear] < 0)
    assert flag.any() and (~flag).any()


def test_pointcloud2_decodes_to_the_occupied_centres(answers):
    _, out, _ = answers
    vox = out["voxels"]
    pc2 = vox["occupied_points_pc2"]
    state, alpha = _array(vox["state"]), _array(vox["alpha"]).astype(np.float32)
    n = int((alpha >= 0.5).sum())
    assert (pc2["height"], pc2["width"], pc2["point_step"], pc2["row_step"]) == (1, n, 16, 16 * n)
    assert pc2["is_bigendian"] is False and pc2["is_dense"] is True
    assert pc2["fields"] == [
        {"name": name, "offset": 4 * i, "datatype": 7, "count": 1} for i, name in enumerate(("x", "y", "z", "alpha"))
    ]
    dtype = np.dtype(
        {
            "names": [f["name"] for f in pc2["fields"]],
            "formats": ["<f4"] * 4,
            "offsets": [f["offset"] for f in pc2["fields"]],
            "itemsize": pc2["point_step"],
        }
    )
    cloud = np.frombuffer(base64.b64decode(pc2["data"]), dtype)
    grid = _grid(vox["grid"])
    centres = grid.index_to_world(np.argwhere(state == 1)).astype(np.float32)
    assert np.array_equal(np.stack([cloud["x"], cloud["y"], cloud["z"]], 1), centres)
    assert np.array_equal(np.stack([cloud["x"], cloud["y"], cloud["z"]], 1), _array(vox["occupied_points"]))
    np.testing.assert_allclose(cloud["alpha"], alpha[state == 1], atol=1e-3)  # alpha_f16 is the rounded copy
    assert np.all(cloud["alpha"] >= 0.5)


def test_octomap_tree_has_the_occupied_leaves_of_the_grid(answers, tmp_path):
    pytest.importorskip("pyoctomap")
    _, out, _ = answers
    vox = out["voxels"]
    assert vox["octomap"]["format"] == "bt" and vox["octomap"]["resolution"] == V
    data = base64.b64decode(vox["octomap"]["data"])
    assert len(data) == vox["octomap"]["bytes"]
    tree = read_octomap(data, tmp_path)
    grid, state = _grid(vox["grid"]), _array(vox["state"])
    assert occupied_leaf_cells(tree, grid) == {tuple(i) for i in np.argwhere(state == 1)}
    assert np.array_equal(octomap_states(tree, grid), state)  # free leaves free, unknown voxels left out


def test_npz_carries_the_same_arrays(answers):
    _, out, npz = answers
    meta = json.loads(str(npz["meta"]))
    pairs = {
        "esdf_distance": out["esdf"]["distance"],
        "esdf_gradient": out["esdf"]["gradient"],
        "esdf_points_distance": out["esdf"]["points"]["distance"],
        "esdf_points_gradient": out["esdf"]["points"]["gradient"],
        "esdf_points_inside": out["esdf"]["points"]["inside"],
        "collision_clearance": out["collision"]["clearance"],
        "collision_flag": out["collision"]["flag"],
        "collision_inside": out["collision"]["inside"],
    }
    for key, a in pairs.items():
        assert npz[key].dtype == _array(a).dtype and np.array_equal(npz[key], _array(a)), key
    assert npz["voxels_occupied_points_pc2"].tobytes() == base64.b64decode(out["voxels"]["occupied_points_pc2"]["data"])
    assert npz["voxels_octomap_bt"].tobytes() == base64.b64decode(out["voxels"]["octomap"]["data"])
    header = {k: v for k, v in out["voxels"]["occupied_points_pc2"].items() if k != "data"}
    assert meta["voxels"]["occupied_points_pc2"] == header
    for section in ("esdf", "collision"):
        settings = {k: v for k, v in out[section].items() if not isinstance(v, dict) or "dtype" not in v}
        settings.pop("points", None)
        assert meta[section] == settings


def test_sub_box_and_unknown_as_free(service_url):
    """A sub-box's field is the field of the occupancy over its box grown by max_distance (echoed as
    occupancy_grid), cropped: obstacles just outside the box count."""
    box = {"bounds_min": [-0.1, -0.2, 0.0], "bounds_max": [0.1, 0.2, 0.2]}
    body = {
        "views": [json_view(PNG, copy.deepcopy(CAM))],
        "outputs": {"esdf": {**box, "voxel_size": V, "max_distance": 0.06, "unknown_as": "free"}},
    }
    with httpx.Client(timeout=120) as client:
        r = client.post(service_url + "/occupancy", json=body)
        assert r.status_code == 200, r.text[:2000]
        esdf = r.json()["esdf"]
        grid, source = _grid(esdf["grid"]), _grid(esdf["occupancy_grid"])
        assert grid.shape == (10, 20, 10) and source.shape == (16, 26, 13)  # 3 voxels more each way, not below z=0
        np.testing.assert_allclose(source.origin, [-0.16, -0.26, 0.0], atol=1e-9)
        body["outputs"] = {
            "voxels": {
                "bounds_min": source.origin.tolist(),
                "bounds_max": source.extent_max.tolist(),
                "voxel_size": V,
                "encoding": ["state_u8"],
            }
        }
        r = client.post(service_url + "/occupancy", json=body)
        assert r.status_code == 200, r.text[:2000]
    state = _array(r.json()["voxels"]["state"])
    assert state.shape == source.shape
    full, _ = signed_distance(state == 1, V, 0.06)  # unknown_as free: only state 1 is an obstacle
    np.testing.assert_allclose(_array(esdf["distance"]), full[3:13, 3:23, 0:10], rtol=0, atol=1e-6)
    assert esdf["unknown_as"] == "free" and "gradient" in esdf


# ---------------------------------------------------------------- the Python client against the real server


def test_client_accessors(service_url):
    oc = pytest.importorskip("occupancy_client")
    view = oc.View.from_bytes(PNG, np.asarray(CAM["K"]), T_world_cam=np.asarray(CAM["T_world_cam"]))
    centres, radii = _spheres(50, seed=3)
    pts = _query_points(WORKSPACE)[:20]
    with oc.OccupancyClient(service_url, timeout=120, retries=0) as client:
        for fmt in ("npz", "json"):
            r = client.occupancy(
                view,
                voxels=oc.Voxels(encoding=("state_u8", "occupied_points_pc2", "octomap_bt"), voxel_size=V),
                esdf=oc.Esdf(voxel_size=V, max_distance=CAP, points=pts),
                collision=oc.Collision(centres, radii),
                response_format=fmt,
            )
            assert r.format == fmt
            f = r.esdf
            assert f.shape == (30, 40, 15) and f.distance.shape == f.shape and f.distance.dtype == np.float32
            assert f.gradient.shape == (*f.shape, 3) and f.unknown_as == "occupied" and f.max_distance == CAP
            expected, _ = signed_distance(r.grid.state != 0, V, CAP)
            np.testing.assert_allclose(f.distance, expected, rtol=0, atol=1e-6)
            idx, _ = r.grid.world_to_index(pts)
            np.testing.assert_allclose(f.at_points.distance, f.distance[tuple(idx.T)], atol=1e-6)
            assert f.at_points.inside.all() and f.at_points.gradient.shape == (20, 3)
            c = r.collision
            assert c.clearance.shape == (50,) and c.colliding.dtype == bool and c.voxel_size == V
            assert np.array_equal(c.colliding, c.clearance < 0) and c.unknown_as == "occupied"
            cloud = r.grid.pointcloud2
            assert cloud.points.dtype.names == ("x", "y", "z", "alpha") and cloud.width == len(cloud.points)
            np.testing.assert_allclose(cloud.xyz(), r.grid.index_to_world(np.argwhere(r.grid.state == 1)), atol=1e-6)
            assert r.grid.octomap_bt.startswith(b"# Octomap OcTree binary file")
        with pytest.raises(oc.InvalidRequest) as e:
            client.occupancy(
                view, voxels=None, esdf=oc.Esdf(max_distance=0.01), collision=oc.Collision([[0, 0, 0]], [0.05])
            )
        assert e.value.errors[0].field == "outputs.collision.spheres[0].radius"


# ---------------------------------------------------------------- bad input: 422 naming the field


def base_request() -> dict:
    return {"views": [json_view(PNG, copy.deepcopy(CAM))], "outputs": {"esdf": {"voxel_size": 0.05}}}


def _esdf(**over):
    def make():
        r = base_request()
        r["outputs"]["esdf"].update(over)
        return r

    return make


def _collision(spheres=None, **over):
    def make():
        r = base_request()
        r["outputs"]["collision"] = {
            "spheres": [{"center": [0.0, 0.0, 0.1], "radius": 0.02}] if spheres is None else spheres,
            **over,
        }
        return r

    return make


def _voxels(**spec):
    def make():
        r = base_request()
        r["outputs"]["voxels"] = spec
        return r

    return make


def _arr(a: np.ndarray) -> dict:
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": base64.b64encode(a.tobytes()).decode()}


MAX_SPHERES = STRICT_LIMITS["--max-spheres"]
SMALL_BOX = {"bounds_min": [-0.05, -0.05, 0.0], "bounds_max": [0.05, 0.05, 0.1]}
BAD = [
    ("max_distance_negative", _esdf(max_distance=-0.1), r"^outputs\.esdf\.max_distance$"),
    ("max_distance_zero", _esdf(max_distance=0.0), r"^outputs\.esdf\.max_distance$"),
    ("max_distance_below_1mm", _esdf(max_distance=0.0005), r"^outputs\.esdf\.max_distance$"),
    ("max_distance_huge", _esdf(max_distance=11.0), r"^outputs\.esdf\.max_distance$"),
    ("max_distance_string", _esdf(max_distance="far"), r"^outputs\.esdf\.max_distance$"),
    ("unknown_as_unknown", _esdf(unknown_as="maybe"), r"^outputs\.esdf\.unknown_as$"),
    ("threshold_zero", _esdf(threshold=0.0), r"^outputs\.esdf\.threshold$"),
    ("voxel_size_too_small", _esdf(voxel_size=0.004), r"^outputs\.esdf\.voxel_size$"),
    ("voxel_size_over_limit", _esdf(voxel_size=0.01), r"^outputs\.esdf\.voxel_size$"),
    ("voxel_size_over_workspace", _esdf(voxel_size=2.0), r"^outputs\.esdf\.voxel_size$"),
    ("grown_box_over_limit", _esdf(**SMALL_BOX, voxel_size=0.005), r"^outputs\.esdf\.voxel_size$"),
    ("bounds_outside", _esdf(bounds_min=[-1.0, 0.0, 0.0]), r"^outputs\.esdf\.bounds_min$"),
    ("bounds_inverted", _esdf(bounds_min=[0.1, 0.1, 0.1], bounds_max=[0.0, 0.2, 0.2]), r"^outputs\.esdf\.bounds_max$"),
    ("encoding_unknown", _esdf(encoding=["sdf_f64"]), r"^outputs\.esdf\.encoding\[0\]$"),
    ("extra_field", _esdf(truncation=0.1), r"^outputs\.esdf\.truncation$"),
    ("points_n_by_2", _esdf(points=[[0.0, 0.0]]), r"^outputs\.esdf\.points\[0\]$"),
    ("points_nan_nested", _esdf(points=[[0.0, NAN, 0.1]]), r"^outputs\.esdf\.points\[0\]\[1\]$"),
    ("points_array_shape", _esdf(points=_arr(np.zeros((4, 2), np.float32))), r"^outputs\.esdf\.points\.shape$"),
    ("points_array_nan", _esdf(points=_arr(np.full((2, 3), np.nan, np.float32))), r"^outputs\.esdf\.points$"),
    ("points_array_inf", _esdf(points=_arr(np.array([[0, 0, np.inf]]))), r"^outputs\.esdf\.points$"),
    (
        "points_over_limit",
        _esdf(points=_arr(np.zeros((STRICT_LIMITS["--max-points"] + 1, 3), np.float32))),
        r"^outputs\.esdf\.points$",
    ),
    (
        "spheres_over_server_limit",
        _collision([{"center": [0.0, 0.0, 0.1], "radius": 0.01}] * (MAX_SPHERES + 1)),
        r"^outputs\.collision\.spheres$",
    ),
    (
        "spheres_over_schema_limit",
        _collision([{"center": [0.0, 0.0, 0.1], "radius": 0.01}] * 10_001),
        r"^outputs\.collision\.spheres$",
    ),
    ("spheres_empty", _collision([]), r"^outputs\.collision\.spheres$"),
    (
        "sphere_radius_negative",
        _collision([{"center": [0.0, 0.0, 0.1], "radius": -0.01}]),
        r"^outputs\.collision\.spheres\[0\]\.radius$",
    ),
    (
        "sphere_radius_at_cap",
        _collision([{"center": [0.0, 0.0, 0.1], "radius": 0.01}, {"center": [0.0, 0.0, 0.1], "radius": 0.2}]),
        r"^outputs\.collision\.spheres\[1\]\.radius$",
    ),
    (
        "sphere_centre_nan",
        _collision([{"center": [0.0, NAN, 0.1], "radius": 0.01}]),
        r"^outputs\.collision\.spheres\[0\]\.center\[1\]$",
    ),
    (
        "sphere_centre_2d",
        _collision([{"center": [0.0, 0.1], "radius": 0.01}]),
        r"^outputs\.collision\.spheres\[0\]\.center$",
    ),
    ("sphere_no_radius", _collision([{"center": [0.0, 0.0, 0.1]}]), r"^outputs\.collision\.spheres\[0\]\.radius$"),
    ("collision_max_distance", _collision(max_distance=-1.0), r"^outputs\.collision\.max_distance$"),
    ("collision_unknown_as", _collision(unknown_as="ignore"), r"^outputs\.collision\.unknown_as$"),
    ("collision_voxel_size_small", _collision(voxel_size=0.001), r"^outputs\.collision\.voxel_size$"),
    ("collision_voxel_size_over_limit", _collision(voxel_size=0.01), r"^outputs\.collision\.voxel_size$"),
    (
        "octomap_off_lattice",
        _voxels(voxel_size=0.05, bounds_min=[-0.275, -0.4, 0.0], encoding=["octomap_bt"]),
        r"^outputs\.voxels\.bounds_min$",
    ),
    ("voxels_encoding_unknown", _voxels(voxel_size=0.05, encoding=["octomap_ot"]), r"^outputs\.voxels\.encoding\[0\]$"),
]


def _post(url: str, body: dict) -> httpx.Response:
    headers = {**AUTH, "Content-Type": "application/json"}
    return httpx.post(url + "/occupancy", content=json.dumps(body), headers=headers, timeout=60)


def test_the_base_request_is_valid(strict_server):
    r = _post(strict_server.url, _collision(max_distance=0.1)())
    assert r.status_code == 200, r.text[:1000]
    out = r.json()
    assert out["esdf"]["grid"]["voxel_size"] == 0.05 and out["collision"]["grid"]["voxel_size"] == 0.05
    assert out["collision"]["max_distance"] == 0.1 and out["esdf"]["max_distance"] == 0.2


@pytest.mark.parametrize("case", BAD, ids=[c[0] for c in BAD])
def test_bad_input_names_the_field(strict_server, case):
    name, build, field_re = case
    r = _post(strict_server.url, build())
    assert r.status_code == 422, r.text[:500]
    body = r.json()
    fields = [d["field"] for d in body["detail"]]
    assert any(re.search(field_re, f) for f in fields), body
    assert all(d["problem"] for d in body["detail"])
    if name == "grown_box_over_limit":
        assert "grown by max_distance" in body["detail"][0]["problem"]


def test_server_still_ready(strict_server):
    assert httpx.get(strict_server.url + "/readyz", timeout=10).status_code == 200
    assert _post(strict_server.url, base_request()).status_code == 200
