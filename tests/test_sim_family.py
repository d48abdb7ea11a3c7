"""Rig families (`occupancy simulate --rig-family`), rig-file validation, and the fixed rig staying what it was.

Fast: the draws are checked without rendering; one tiny scene (a test family with 32..64 px images, 3 head poses)
goes through `occupancy simulate --rig-family` end to end.
"""

from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from occupancy.camera import validate_intrinsics
from occupancy.sim import objects as so
from occupancy.sim.family import DEFAULT_FAMILY, HELDOUT_FAMILY, draw_rig, load_family, scene_rig
from occupancy.sim.render import Lighting, projection_matrix, view_matrix
from occupancy.sim.rig import frustum_coverage, load_rig, rig_cameras, workspace_grid
from occupancy.sim.schema import MAX_CAMERA_DISTANCE_M, RigError, validate_family, validate_rig

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE_RIG = ROOT / "docs" / "examples" / "my_rig.json"
FAMILY = load_family()
HELDOUT = load_family(HELDOUT_FAMILY)
ASPECTS = {(16, 9), (4, 3), (1, 1)}


# ---------------------------------------------------------------- the fixed rig is unchanged


def _fixed_rig_digests() -> dict[str, str]:
    """Digests of what the fixed rig's scenes are made of: its RNG stream of objects and light, its cameras and
    the matrices TinyRenderer gets. Written against the code before rig families existed (same values there)."""
    rig = load_rig()
    rng = np.random.default_rng([0, 0])
    objects = [asdict(so.sample_object(rng)) for _ in range(40)]
    light = Lighting.sample(rig["lighting"], rng).to_dict()
    cams = rig_cameras(rig)
    r = lambda a: np.round(np.asarray(a, float), 9).tolist()  # noqa: E731
    cameras = [[c.name, c.role, c.head_pose, r(c.camera.K), r(c.camera.T_world_cam)] for c in cams]
    gl = [[r(projection_matrix(c.camera, 0.05, 3.0)), r(view_matrix(c.camera))] for c in cams]
    return {
        name: hashlib.sha256(json.dumps(x, sort_keys=True).encode()).hexdigest()[:16]
        for name, x in (("objects", objects), ("light", light), ("cameras", cameras), ("gl", gl))
    }


def test_fixed_rig_stream_and_cameras_unchanged():
    assert _fixed_rig_digests() == {
        "objects": "24af4f1dc31f273f",
        "light": "c87d60a9e357bfe4",
        "cameras": "8b2bc941bfaf331f",
        "gl": "489774facfe5fcbb",
    }
    assert "objects" not in load_rig() and so.ObjectDraw.from_rig(load_rig()) is None  # the fixed rig's own draw


def test_engine_distance_limit_is_the_schema_one():
    from occupancy.engine import MAX_CAMERA_DISTANCE_M as engine_limit

    assert MAX_CAMERA_DISTANCE_M == engine_limit


# ---------------------------------------------------------------- family draws (no rendering)


def _in(value, lo_hi, tol=1e-6) -> bool:
    return lo_hi[0] - tol <= value <= lo_hi[1] + tol


def _check_lens(cam: dict, lens: dict) -> None:
    w, h = cam["width"], cam["height"]
    assert _in(w, lens["width_px"]) and w % lens["width_step_px"] == 0, cam
    ratios = {tuple(int(x) for x in a.split(":")) for a in lens["aspect_ratios"]}
    assert any(abs(h - w * b / a) <= 0.5 for a, b in ratios), cam
    assert _in(cam["hfov_deg"], lens["hfov_deg"]), cam
    assert all(_in(d, lens["principal_offset_px"]) for d in cam["principal_offset_px"]), cam


def _check_rig_in_family(rig: dict, fam: dict) -> None:
    h, s, o = fam["head"], fam["static_cameras"], fam["objects"]
    pivot = rig["head"]["pivot"]
    assert _in(pivot[0], h["pivot_x"]) and _in(pivot[1], h["pivot_y"]) and _in(pivot[2], h["pivot_z"])
    n = rig["head"]["num_poses"]
    assert _in(n, h["num_poses"]) and n % 2 == 1
    half = (rig["head"]["yaw_max_deg"] - rig["head"]["yaw_min_deg"]) / 2
    assert _in(half, h["pan_half_range_deg"])
    hc = rig["head_cameras"]
    left, right, rgbd = (np.array(hc[k]["offset"]) for k in ("eye_left", "eye_right", "head_rgbd"))
    assert _in(np.linalg.norm(right - left), h["eye_baseline_m"]) and right[0] > left[0]
    mid = (left + right) / 2
    assert _in(np.linalg.norm(mid), h["neck_length_m"]) and mid[1] <= 1e-9 and mid[2] >= -1e-9  # above, in front
    assert _in(mid[1] - rgbd[1], h["rgbd_above_eyes_m"])
    for k in ("eye_left", "eye_right"):
        _check_lens(hc[k], h["eyes"])
    lens_of = lambda c: (c["width"], c["height"], c["hfov_deg"])  # noqa: E731
    assert lens_of(hc["eye_left"]) == lens_of(hc["eye_right"])  # a stereo pair
    _check_lens(hc["head_rgbd"], h["head_rgbd"])
    statics = rig["static_cameras"]["cameras"]
    assert _in(len(statics), s["count"])
    ws = rig["workspace"]
    centre = (np.array(ws["bounds_min"]) + np.array(ws["bounds_max"])) / 2
    for cam in statics:
        v = np.array(cam["eye"]) - centre
        assert _in(np.linalg.norm(v), s["distance_m"]), cam
        assert _in(np.degrees(np.arcsin(v[2] / np.linalg.norm(v))), s["elevation_deg"], 1e-4), cam
        assert np.all(np.abs(np.array(cam["target"]) - centre) <= s["target_jitter_m"] + 1e-6), cam
        _check_lens(cam, s["lens"])
    assert _in(rig["physics"]["objects_per_scene"], o["per_scene"])
    assert rig["objects"] == {"types": o["types"], "scale": o["scale"]}
    assert rig["lighting"] == {k: v for k, v in fam["lighting"].items() if not k.startswith("_doc")}


def _check_physical(rig: dict) -> None:
    """Every camera passes the engine's limits: FOVs 1..179 deg, principal point within 2 image sizes, centre
    within 10 m of the box; and the head looks at the workspace."""
    ws = rig["workspace"]
    lo, hi = np.array(ws["bounds_min"]), np.array(ws["bounds_max"])
    for sc in rig_cameras(rig):
        cam = sc.camera
        validate_intrinsics(cam.K, cam.width, cam.height)
        c = cam.center_world
        assert np.linalg.norm(c - np.clip(c, lo, hi)) <= MAX_CAMERA_DISTANCE_M
        assert c[2] > 0.1, sc.name  # above the table
    grid = workspace_grid(rig)
    n = rig["head"]["num_poses"]
    cams = {sc.name: sc.camera for sc in rig_cameras(rig)}
    assert frustum_coverage(cams[f"head_rgbd_{n // 2:02d}"], grid.centers()[::7]).mean() > 0.2
    assert frustum_coverage(cams["static_0"], grid.centers()[::7]).mean() > 0.2


@pytest.mark.parametrize("fam", [FAMILY, HELDOUT], ids=["default", "heldout"])
def test_family_draws_are_deterministic_within_range_and_physical(fam):
    rigs = [scene_rig(fam, seed, i) for seed in (0, 7) for i in range(60)]
    assert scene_rig(fam, 7, 3) == rigs[63] and scene_rig(fam, 0, 0) == rigs[0]
    assert len({json.dumps(r, sort_keys=True) for r in rigs}) == len(rigs)  # a new rig per scene
    for rig in rigs:
        _check_rig_in_family(rig, fam)
        _check_physical(rig)
    # the ranges are used, not a corner of them
    widths = [r["head_cameras"]["eye_left"]["width"] for r in rigs]
    assert min(widths) < 250 and max(widths) > 400
    counts = {len(r["static_cameras"]["cameras"]) for r in rigs}
    assert counts == set(range(fam["static_cameras"]["count"][0], fam["static_cameras"]["count"][1] + 1))


def test_family_object_draw_widens_the_set():
    draw = so.ObjectDraw.from_rig(scene_rig(FAMILY, 0, 0))
    rng = np.random.default_rng(5)
    specs = [so.sample_object(rng, draw) for _ in range(600)]
    types = {s.type for s in specs}
    assert set(so.EXTRA_OBJECT_TYPES) <= types and {"mug", "block", "blob"} <= types
    legacy = [so.sample_object(np.random.default_rng(5)) for _ in range(1)]
    assert legacy[0].type in so.OBJECT_TYPES
    for s in specs:  # every size scaled by 0.5..1.5 of the type's own range
        assert s.bounding_radius > 0 and s.volume > 0
        if s.type == "marble":
            assert 0.5 * 0.012 - 1e-5 <= s.size["radius"] <= 1.5 * 0.025 + 1e-5
        if s.kind == "mesh":
            lo, hi = so.MESH_ASSETS[s.type][1]
            assert 0.5 * lo - 1e-5 <= s.scale <= 1.5 * hi + 1e-5 and s.size["extent"] == s.scale


# ---------------------------------------------------------------- the held-out family


def test_heldout_and_default_families_draw_the_same_scenes_for_a_seed():
    """A held-out scene and the default family's scene of the same seed and index share the random stream after
    the rig (objects, layout, light: the matched in-family twin of docs/results.md) and every draw whose range the
    two families share (the head's placement and poses, the static cameras' count, image sizes and targets)."""
    for seed, index in ((22, 0), (22, 17), (5, 3)):
        rng_default, rng_heldout = np.random.default_rng([seed, index]), np.random.default_rng([seed, index])
        default, heldout = draw_rig(FAMILY, rng_default), draw_rig(HELDOUT, rng_heldout)
        assert rng_default.bit_generator.state == rng_heldout.bit_generator.state
        assert default["head"] == heldout["head"]
        ds, hs = default["static_cameras"]["cameras"], heldout["static_cameras"]["cameras"]
        shared = [(c["width"], c["height"], c["target"]) for c in ds]
        assert shared == [(c["width"], c["height"], c["target"]) for c in hs]
        assert all(d["hfov_deg"] != h["hfov_deg"] and d["eye"] != h["eye"] for d, h in zip(ds, hs, strict=True))


HELDOUT_DIMENSIONS = {  # documented in rig_family_heldout.json's _doc_heldout
    "static camera distance": ("static_cameras", "distance_m"),
    "static lens FOV": ("static_cameras", "lens", "hfov_deg"),
    "eye lens FOV": ("head", "eyes", "hfov_deg"),
    "head RGB-D lens FOV": ("head", "head_rgbd", "hfov_deg"),
    "eye baseline": ("head", "eye_baseline_m"),
}


def _get(d: dict, path: tuple):
    for k in path:
        d = d[k]
    return d


def test_heldout_ranges_lie_outside_the_default_family():
    doc = HELDOUT["_doc_heldout"]
    for what, path in HELDOUT_DIMENSIONS.items():
        a, b = _get(FAMILY, path), _get(HELDOUT, path)
        assert b[0] > a[1] or b[1] < a[0], (what, a, b)  # disjoint
        assert f"{b[0]:g}..{b[1]:g}" in doc and f"{a[0]:g}..{a[1]:g}" in doc, what

    def without(fam):
        fam = copy.deepcopy(fam)
        for path in HELDOUT_DIMENSIONS.values():
            _get(fam, path[:-1]).pop(path[-1])
        return {k: v for k, v in fam.items() if not k.startswith("_doc")}

    assert without(FAMILY) == without(HELDOUT)  # everything else drawn from the default family's ranges
    centre = np.array([0.0, 0.0, 0.15])
    for i in range(30):
        rig = scene_rig(HELDOUT, 0, i)
        for cam in rig["static_cameras"]["cameras"]:
            assert np.linalg.norm(np.array(cam["eye"]) - centre) > FAMILY["static_cameras"]["distance_m"][1]
            assert cam["hfov_deg"] < FAMILY["static_cameras"]["lens"]["hfov_deg"][0]
        assert rig["head_cameras"]["eye_left"]["hfov_deg"] > FAMILY["head"]["eyes"]["hfov_deg"][1]


def test_calibration_error_section():
    for fam in (FAMILY, HELDOUT):
        ce = fam["calibration_error"]
        assert 0 <= ce["position_m"][0] <= ce["position_m"][1] <= 0.01
        assert 0 <= ce["rotation_deg"][0] <= ce["rotation_deg"][1] <= 1.0
    bad = copy.deepcopy(FAMILY)
    bad["calibration_error"]["rotation_deg"] = [0.0, 30.0]
    with pytest.raises(RigError, match=r"fam.json: calibration_error.rotation_deg\[1\]: out of range"):
        validate_family(bad, "fam.json")


# ---------------------------------------------------------------- rig-file validation


def _rig_error(mutate, validate=validate_rig, base=None) -> RigError:
    data = copy.deepcopy(base or json.loads((ROOT / "occupancy" / "sim" / "rig.json").read_text()))
    mutate(data)
    with pytest.raises(RigError) as e:
        validate(data, "bad.json")
    return e.value


def test_rig_errors_name_file_key_and_problem():
    e = _rig_error(lambda r: r["head"].update(tilt_degs=r["head"].pop("tilt_deg")))
    msg = str(e)
    assert "bad.json: head.tilt_degs: unknown key; did you mean 'tilt_deg'?" in msg, msg
    assert "bad.json: head.tilt_deg: missing key" in msg, msg
    e = _rig_error(lambda r: r["head"].pop("num_poses"))
    assert (e.path, e.key, e.problem) == ("bad.json", "head.num_poses", "missing key")
    e = _rig_error(lambda r: r["head"].update(tilt_deg="44"))
    assert e.key == "head.tilt_deg" and e.problem.startswith("wrong type") and "'44'" in e.problem, e
    e = _rig_error(lambda r: r["head"].update(num_poses=15.0))
    assert e.key == "head.num_poses" and e.problem.startswith("wrong type"), e
    e = _rig_error(lambda r: r["head_cameras"]["eye_left"].update(hfov_deg=200.0))
    assert e.key == "head_cameras.eye_left.hfov_deg" and e.problem.startswith("out of range"), e
    e = _rig_error(lambda r: r["static_cameras"]["cameras"][1].update(eye=[0.4, 0.7]))
    assert e.key == "static_cameras.cameras[1].eye" and "at least 3" in e.problem, e
    e = _rig_error(lambda r: r["workspace"].update(bounds_max=[0.3, -0.5, 0.3]))
    assert e.key == "workspace.bounds_max" and "must exceed bounds_min" in e.problem, e
    e = _rig_error(lambda r: r["lighting"].update(ambient=[0.7, 0.5]))
    assert e.key == "lighting.ambient" and "low <= high" in e.problem, e
    e = _rig_error(lambda r: r["physics"].update(objects_per_scene=50, max_attempts=1))
    assert e.key == "physics.objects_per_scene" and "must be <= max_attempts (1)" in e.problem, e
    e = _rig_error(lambda r: r.update(comment="x"))
    assert e.key == "comment" and "unknown key" in e.problem
    # physical limits: a valid horizontal FOV on a 1:10 image gives a vertical FOV over 179 deg
    e = _rig_error(lambda r: r["head_cameras"]["head_rgbd"].update(width=64, height=640, hfov_deg=175.0))
    assert e.key == "head_cameras.head_rgbd" and "field of view" in e.problem, e
    e = _rig_error(lambda r: r["static_cameras"]["cameras"][0].update(eye=[20.0, 0.0, 3.0]))
    assert e.key == "static_cameras.cameras[0].eye" and "from the workspace box" in e.problem, e
    # _doc keys are comments anywhere
    rig = load_rig()
    rig["head"]["_doc_more"] = "fine"
    rig["static_cameras"]["cameras"][0]["_doc"] = "fine"
    assert validate_rig(rig) is rig


def test_family_errors_name_file_key_and_problem():
    e = _rig_error(lambda f: f["head"]["eyes"].update(hfov=[45, 90]), validate_family, FAMILY)
    assert "bad.json: head.eyes.hfov: unknown key; did you mean 'hfov_deg'?" in str(e), e
    e = _rig_error(lambda f: f["static_cameras"].update(count=[4, 1]), validate_family, FAMILY)
    assert e.key == "static_cameras.count" and "low <= high" in e.problem
    e = _rig_error(lambda f: f["objects"]["types"].update(anvil=1.0), validate_family, FAMILY)
    assert e.key == "objects.types" and "anvil" in e.problem
    e = _rig_error(lambda f: f.pop("calibration_error"), validate_family, FAMILY)
    assert (e.key, e.problem) == ("calibration_error", "missing key")
    e = _rig_error(lambda f: f["physics"].update(max_attempts=3), validate_family, FAMILY)
    assert e.key == "objects" and "per_scene: its largest count 8 exceeds physics.max_attempts (3)" in e.problem, e


def test_simulate_rejects_a_bad_rig_file_by_name(tmp_path, capsys):
    from occupancy_cli.main import main

    rig = json.loads((ROOT / "occupancy" / "sim" / "rig.json").read_text())
    rig["head"]["tilt_deg"] = 120.0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(rig))
    with pytest.raises(SystemExit) as e:
        main(["simulate", "--rig", str(bad), "--out", str(tmp_path / "out"), "--scenes", "1"])
    assert str(e.value.code).startswith(f"occupancy: error: {bad}: head.tilt_deg: out of range"), e.value.code
    assert not (tmp_path / "out").exists()
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(SystemExit) as e:
        main(["simulate", "--rig-family", str(tmp_path / "broken.json"), "--out", str(tmp_path / "o"), "--scenes", "1"])
    assert "broken.json: (file): not valid JSON" in str(e.value.code)
    with pytest.raises(SystemExit) as e:  # argparse: not both
        main(["simulate", "--rig", str(bad), "--rig-family", str(DEFAULT_FAMILY), "--out", str(tmp_path / "o")])
    assert e.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


def test_shipped_files_validate_and_the_example_rig_sees_its_workspace():
    load_rig()
    load_family(DEFAULT_FAMILY)
    load_family(HELDOUT_FAMILY)
    rig = load_rig(EXAMPLE_RIG)
    grid = workspace_grid(rig)
    cams = {sc.name: sc.camera for sc in rig_cameras(rig)}
    n = rig["head"]["num_poses"]
    assert len(cams) == 3 * n + len(rig["static_cameras"]["cameras"])
    for name in [f"head_rgbd_{n // 2:02d}", *(c["name"] for c in rig["static_cameras"]["cameras"])]:
        assert frustum_coverage(cams[name], grid.centers()).mean() > 0.9, name


# ---------------------------------------------------------------- one tiny family scene, end to end


def _tiny_family() -> dict:
    fam = copy.deepcopy(FAMILY)
    for lens in (fam["head"]["eyes"], fam["head"]["head_rgbd"], fam["static_cameras"]["lens"]):
        lens.update(width_px=[32, 64])
    fam["head"]["num_poses"] = [3, 3]
    fam["static_cameras"]["count"] = [1, 2]
    fam["objects"]["per_scene"] = [1, 2]
    fam["table"].update(texture_px=64, floor_texture_px=32)
    return fam


def test_simulate_rig_family_end_to_end(tmp_path):
    from occupancy.data import Scene, load_split
    from occupancy.sim.generate import _rounded
    from occupancy_cli.main import main

    fam = _tiny_family()
    path = tmp_path / "tiny_family.json"
    path.write_text(json.dumps(fam))
    out = tmp_path / "data"
    main(["simulate", "--rig-family", str(path), "--out", str(out), "--scenes", "1", "--seed", "3", "--workers", "1"])
    assert load_split(out) == {"train": ["scene_0000"], "eval": []}
    summary = json.loads((out / "dataset.json").read_text())
    assert summary["rig_family"] == _rounded(fam) and summary["rig_family_file"] == str(path) and "rig" not in summary
    scene = Scene.load(out / "scene_0000")
    rig = load_rig(scene.root / "rig.json")  # the scene describes itself, and its rig is a valid rig file
    assert rig == scene_rig(fam, 3, 0) == draw_rig(fam, np.random.default_rng([3, 0]))
    assert rig["physics"]["time_step"] == fam["physics"]["time_step"]  # exact, not rounded
    expected = rig_cameras(rig)
    assert list(scene.cameras) == [sc.name for sc in expected]
    for sc in expected:
        got = scene.cameras[sc.name]
        assert (got.role, got.head_pose) == (sc.role, sc.head_pose)
        assert (got.camera.width, got.camera.height) == (sc.camera.width, sc.camera.height)
        np.testing.assert_allclose(got.camera.K, sc.camera.K, atol=1e-8)
        np.testing.assert_allclose(got.camera.T_world_cam, sc.camera.T_world_cam, atol=1e-8)
        assert scene.rgb(sc.name).shape == (sc.camera.height, sc.camera.width, 3)
    assert 1 <= len(scene.objects) <= 2 and scene.num_head_poses == 3


def test_scenes_whose_objects_all_leave_the_box_are_listed_and_warned_about(tmp_path, capsys):
    from occupancy_cli.main import main

    fam = _tiny_family()
    fam["objects"]["per_scene"] = [2, 2]
    fam["physics"].update(max_attempts=2, drop_footprint_min=[0.8, 0.8], drop_footprint_max=[0.9, 0.9])
    path = tmp_path / "outside.json"
    path.write_text(json.dumps(fam))
    out = tmp_path / "data"
    main(["simulate", "--rig-family", str(path), "--out", str(out), "--scenes", "1", "--seed", "3", "--workers", "1"])
    summary = json.loads((out / "dataset.json").read_text())
    assert summary["scenes_short_of_objects"] == [{"scene": "scene_0000", "objects": 0, "asked": 2}]
    err = capsys.readouterr().err
    assert "warning: 1 scene(s) hold fewer objects than asked" in err and "scene_0000 0 of 2" in err, err


def test_off_axis_principal_point_renders_where_K_says(tmp_path):
    """A camera's own principal-point offset moves the image by exactly that offset (off-axis frustum)."""
    import pybullet as pb

    from occupancy.camera import Camera
    from occupancy.sim.render import render
    from occupancy.sim.rig import principal_shift, rig_intrinsics
    from occupancy_client.protocol import look_at

    rig = load_rig()
    light = Lighting((0.3, 0.2, 0.9), (1.0, 1.0, 1.0), 3.0, 0.6, 0.4, 0.0)
    T = look_at(np.array([-0.4, 0.2, 0.6]), np.array([0.1, 0.0, 0.0]), up=np.array([0.2, 0.3, 1.0]))
    K0 = rig_intrinsics(rig, 160, 120, 60.0)
    pix = np.array([50.0, 40.0, 1.0])
    ray = T[:3, :3] @ np.linalg.solve(K0, pix)
    centre = T[:3, 3] + 0.6 * ray / np.linalg.norm(ray)
    mesh = so.sphere_mesh(0.03, 48, 96).write_obj(tmp_path / "sphere.obj")
    cid = pb.connect(pb.DIRECT)
    try:
        vis = pb.createVisualShape(pb.GEOM_MESH, fileName=str(mesh), physicsClientId=cid)
        body = pb.createMultiBody(0, -1, vis, basePosition=centre.tolist(), physicsClientId=cid)
        means = {}
        for offset in ((0.0, 0.0), (3.0, -2.0)):
            cam = Camera(rig_intrinsics(rig, 160, 120, 60.0, list(offset)), 160, 120, T)
            assert principal_shift(rig, cam) == offset
            _, _, seg = render(cid, cam, light, 0.05, 3.0, shift=principal_shift(rig, cam))
            v, u = np.nonzero(seg == body)
            means[offset] = np.array([u.mean(), v.mean()])
    finally:
        pb.disconnect(cid)
    np.testing.assert_allclose(means[(3.0, -2.0)] - means[(0.0, 0.0)], [3.0, -2.0], atol=0.1)
