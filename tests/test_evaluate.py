"""`occupancy eval`'s per-scene source settings, targets, dataset blocks and acceptance lines.

Fast: scenes are built in memory or written as tiny dataset folders (128x72 images, a box on the table, exact depth
and GT occupancy), no simulation and no model.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from occupancy import metrics
from occupancy.camera import Camera, intrinsics_from_fov
from occupancy.data import (
    EVAL_SETTING_PRESETS,
    EVAL_SETTINGS,
    EVAL_SOURCE_SETTINGS,
    POSE_ERROR_DEG,
    POSE_ERROR_M,
    DataError,
    Scene,
    SceneCamera,
    evenly_spaced_poses,
    expand_settings,
    setting_cameras,
    setting_source_cameras,
    write_depth,
    write_rgb,
)
from occupancy.evaluate import (
    MODEL_NAME,
    SGBM_NAME,
    EmptyPredictor,
    OccupancyGridPredictor,
    OraclePredictor,
    Totals,
    acceptance_lines,
    dataset_blocks,
    evaluate_dataset,
    merge_results,
    results_markdown,
    run_eval,
    summarize,
    target_cameras,
    write_results,
)
from occupancy.grid import WorkspaceGrid
from occupancy.model_files import accuracy_summary
from occupancy_cli.main import build_parser
from occupancy_client.protocol import look_at

WS_MIN, WS_MAX = (-0.3, -0.4, 0.0), (0.3, 0.4, 0.3)
BOX_MIN, BOX_MAX = np.array([-0.06, -0.05, 0.0]), np.array([0.04, 0.07, 0.12])
W, H = 128, 72  # SGBM needs an image wider than its 96 disparities


def rig_cameras(num_poses: int, num_static: int) -> list[SceneCamera]:
    """A rig: the head pans over `num_poses` poses (eye pair + head RGB-D at each), `num_static` static cameras."""
    K = intrinsics_from_fov(W, H, 70.0, (W - 1) / 2, (H - 1) / 2)
    target = np.array([0.0, 0.0, 0.05])
    cams = []
    for i in range(num_poses):
        y = 0.3 - 0.6 * i / max(num_poses - 1, 1)
        T = look_at(np.array([-0.55, y, 0.55]), target)
        for role, offset in (
            ("eye_left", -0.03 * T[:3, 0]),
            ("eye_right", 0.03 * T[:3, 0]),
            ("head_rgbd", -0.05 * T[:3, 1]),
        ):
            Tc = T.copy()
            Tc[:3, 3] += offset
            cams.append(SceneCamera(Camera(K, W, H, Tc, None, f"{role}_{i:02d}"), role, i))
    for k in range(num_static):
        a = 2 * np.pi * k / num_static
        T = look_at(np.array([0.8 * np.cos(a), 0.8 * np.sin(a), 0.6]), target)
        cams.append(SceneCamera(Camera(K, W, H, T, None, f"static_{k}"), "static_rgbd", None))
    return cams


def memory_scene(num_poses: int = 15, num_static: int = 3, name: str = "scene_a") -> Scene:
    cams = {c.name: c for c in rig_cameras(num_poses, num_static)}
    return Scene(Path("/nonexistent") / name, WorkspaceGrid(WS_MIN, WS_MAX, 0.01), cams)


def box_depth(cam: Camera) -> np.ndarray:
    """(H, W) z-depth of the box or the table plane z = 0 (NaN: no hit)."""
    origins, dirs, z_scale = cam.rays()
    with np.errstate(divide="ignore", invalid="ignore"):
        t_table = np.where(dirs[:, 2] < 0, -origins[:, 2] / dirs[:, 2], np.inf)
        t1, t2 = (BOX_MIN - origins) / dirs, (BOX_MAX - origins) / dirs
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    t = np.where((t_far >= t_near) & (t_far > 0), np.minimum(t_table, t_near), t_table)
    depth = t * z_scale
    depth[~np.isfinite(depth)] = np.nan
    return depth.reshape(cam.height, cam.width)


def write_tiny_dataset(root: Path, num_poses: int, num_static: int = 3, scenes: int = 1) -> Path:
    """A dataset folder of `scenes` eval scenes of one rig: a box on the table, exact depth and GT occupancy."""
    grid = WorkspaceGrid(WS_MIN, WS_MAX, 0.01)
    centres = grid.centers().reshape(*grid.shape, 3)
    labels = np.all((centres >= BOX_MIN) & (centres <= BOX_MAX), axis=-1).astype(np.uint8)
    rng = np.random.default_rng(num_poses)
    names = []
    for s in range(scenes):
        scene = root / f"scene_{s:04d}"
        cams = rig_cameras(num_poses, num_static)
        for c in cams:
            write_rgb(scene / "rgb" / f"{c.name}.png", rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
            write_rgb(scene / "empty" / f"{c.name}.png", np.full((H, W, 3), 128, np.uint8))
            write_depth(scene / "depth" / f"{c.name}.png", box_depth(c.camera))  # every camera, as the simulator
        meta = {
            "workspace": {"bounds_min": list(WS_MIN), "bounds_max": list(WS_MAX), "voxel_size": 0.01},
            "cameras": [{**c.camera.to_dict(), "role": c.role, "head_pose": c.head_pose} for c in cams],
        }
        (scene / "cameras.json").write_text(json.dumps(meta))
        np.savez(scene / "occupancy.npz", labels=labels, origin=np.array(WS_MIN), voxel_size=0.01)
        names.append(scene.name)
    (root / "split.json").write_text(json.dumps({"train": [], "eval": names}))
    return root


# ---------------------------------------------------------------- settings


def test_cli_settings_are_the_data_settings_and_presets():
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    settings = next(a for a in sub.choices["eval"]._actions if "--settings" in a.option_strings)
    assert list(settings.choices) == [*EVAL_SETTINGS, *EVAL_SETTING_PRESETS]
    args = build_parser().parse_args(["eval", "--data", "a", "b", "--settings", "views", "left_lmr"])
    assert args.data == ["a", "b"] and expand_settings(args.settings) == [*EVAL_SETTING_PRESETS["views"], "left_lmr"]


def test_views_preset_and_unknown_settings():
    assert EVAL_SETTING_PRESETS["views"] == (
        "left_n1",
        "left_n2",
        "left_n3",
        "left_n5",
        "left_n8",
        "static_only",
        "left_lmr_pose_error",
    )
    assert expand_settings(["left_mid", "views", "left_n3"]) == ["left_mid", *EVAL_SETTING_PRESETS["views"]]
    with pytest.raises(KeyError, match="left_n4"):
        expand_settings(["left_n4"])


def test_evenly_spaced_poses():
    assert evenly_spaced_poses(15, 1) == [7]
    assert evenly_spaced_poses(15, 2) == [0, 14]
    assert evenly_spaced_poses(15, 3) == [0, 7, 14]
    assert evenly_spaced_poses(15, 5) == [0, 4, 7, 11, 14]  # 3.5 and 10.5 round half up
    assert evenly_spaced_poses(15, 8) == [0, 2, 4, 6, 8, 10, 12, 14]
    assert evenly_spaced_poses(4, 5) == [0, 1, 2, 3] and evenly_spaced_poses(1, 3) == [0]  # fewer poses: all
    for n in range(1, 30):
        assert evenly_spaced_poses(n, 1) == [n // 2]
        for count in (2, 3, 5, 8):
            poses = evenly_spaced_poses(n, count)
            assert len(poses) == min(n, count) and poses == sorted(set(poses))
            assert poses[0] == 0 and poses[-1] == n - 1
            gaps = np.diff(poses)
            assert len(gaps) == 0 or gaps.max() - gaps.min() <= 1  # as even as integers allow
            if count == 3 and n >= 3:
                assert poses == [0, n // 2, n - 1]  # left_lmr's right, mid and left poses


def test_paper_settings_unchanged():
    scene = memory_scene(15)
    assert setting_cameras(scene, "left_mid") == ["eye_left_07"]
    assert setting_cameras(scene, "stereo_mid") == ["eye_left_07", "eye_right_07"]
    assert setting_cameras(scene, "left_lmr") == ["eye_left_14", "eye_left_07", "eye_left_00"]
    assert list(EVAL_SOURCE_SETTINGS) == ["left_mid", "stereo_mid", "left_lmr"]


@pytest.mark.parametrize("num_poses", [15, 6, 4, 2])
def test_settings_are_built_from_each_scenes_own_cameras(num_poses):
    scene = memory_scene(num_poses, num_static=2 if num_poses < 5 else 4)
    for count in (1, 2, 3, 5, 8):
        names = setting_cameras(scene, f"left_n{count}")
        poses = evenly_spaced_poses(num_poses, count)
        assert names == [f"eye_left_{p:02d}" for p in reversed(poses)]
        assert all(scene.cameras[n].role == "eye_left" for n in names)
        assert len(names) == min(count, num_poses)
    assert setting_cameras(scene, "left_n1") == setting_cameras(scene, "left_mid")
    if num_poses >= 3:
        assert setting_cameras(scene, "left_n3") == setting_cameras(scene, "left_lmr")
    assert setting_cameras(scene, "static_only") == scene.find("static_rgbd")
    assert len(setting_cameras(scene, "static_only")) == (2 if num_poses < 5 else 4)
    assert setting_cameras(scene, "left_lmr_pose_error") == setting_cameras(scene, "left_lmr")


def test_pose_error_setting_is_exact_and_deterministic():
    scene = memory_scene(15)
    names = setting_cameras(scene, "left_lmr_pose_error")
    perturbed = setting_source_cameras(scene, "left_lmr_pose_error")
    again = setting_source_cameras(memory_scene(15), "left_lmr_pose_error")
    other_scene = setting_source_cameras(memory_scene(15, name="scene_b"), "left_lmr_pose_error")
    offsets = []
    for name, cam, cam2, cam3 in zip(names, perturbed, again, other_scene, strict=True):
        true = scene.camera(name)
        np.testing.assert_array_equal(cam.T_world_cam, cam2.T_world_cam)  # seeded: the same every time
        assert not np.allclose(cam.T_world_cam, cam3.T_world_cam)  # and per scene
        assert np.array_equal(cam.K, true.K) and (cam.width, cam.height) == (true.width, true.height)
        offset = cam.center_world - true.center_world
        assert np.linalg.norm(offset) == pytest.approx(POSE_ERROR_M, abs=1e-12)
        angle = Rotation.from_matrix(true.T_world_cam[:3, :3].T @ cam.T_world_cam[:3, :3]).magnitude()
        assert np.rad2deg(angle) == pytest.approx(POSE_ERROR_DEG, abs=1e-9)
        offsets.append(offset)
    assert not np.allclose(offsets[0], offsets[1])  # per view
    for setting in ("left_lmr", "left_n8", "static_only"):
        for name, cam in zip(setting_cameras(scene, setting), setting_source_cameras(scene, setting), strict=True):
            np.testing.assert_array_equal(cam.T_world_cam, scene.camera(name).T_world_cam)


def test_static_only_targets_exclude_the_sources():
    scene = memory_scene(15)
    everything = target_cameras(scene)
    assert everything == ["static_0", "static_1", "static_2", "head_rgbd_07"]
    assert target_cameras(scene, setting_cameras(scene, "left_lmr")) == everything
    assert target_cameras(scene, setting_cameras(scene, "static_only")) == ["head_rgbd_07"]


def test_free_voxel_false_positive_rate():
    gt = np.zeros((4, 5, 2), bool)
    gt[0, 0, 0] = True
    pred = np.zeros_like(gt)
    pred[0, 0, 0] = pred[1, 1, 1] = pred[2, 2, 0] = True
    assert metrics.free_voxel_false_positive_rate(pred, gt) == pytest.approx(2 / 39)
    assert metrics.free_voxel_false_positive_rate(gt, gt) == 0.0
    assert np.isnan(metrics.free_voxel_false_positive_rate(pred, np.ones_like(gt)))
    assert metrics.iou(pred, gt) == pytest.approx(1 / 3)


# ---------------------------------------------------------------- datasets


class RecordingPredictor(OccupancyGridPredictor):
    """Reads its sources (as the model does): records the cameras it is given, predicts the empty workspace."""

    name = MODEL_NAME
    uses_sources = True

    def __init__(self):
        self.calls = []

    def predict(self, scene, sources, metric_grid, cameras=None):
        self.calls.append((list(sources), cameras))
        return self.from_occupied(np.zeros(metric_grid.shape, bool), metric_grid)


@pytest.fixture(scope="module")
def tiny_datasets(tmp_path_factory) -> tuple[Path, Path]:
    """Two rigs: 15 head poses and 3 static cameras; 2 head poses and 2 static cameras."""
    root = tmp_path_factory.mktemp("rigs")
    return write_tiny_dataset(root / "default", 15), write_tiny_dataset(root / "heldout", 2, num_static=2)


def test_predictors_get_the_perturbed_poses_and_the_true_ones_define_occlusion(tiny_datasets):
    scenes = [Scene.load(tiny_datasets[0] / "scene_0000")]
    recorder = RecordingPredictor()
    rows, info = evaluate_dataset(scenes, [(recorder, {})], ["left_lmr", "left_lmr_pose_error"], 0.005)
    (lmr_sources, lmr_cams), (err_sources, err_cams) = recorder.calls
    assert lmr_sources == err_sources
    for name, a, b in zip(lmr_sources, lmr_cams, err_cams, strict=True):
        np.testing.assert_array_equal(a.T_world_cam, scenes[0].camera(name).T_world_cam)
        assert np.linalg.norm(b.center_world - a.center_world) == pytest.approx(POSE_ERROR_M, abs=1e-12)
    # the empty prediction does not depend on the poses, and occlusion is of the true ones: identical rows
    for key in ("mae_depth_m", "mae_occluded_m", "iou", "free_voxel_fp"):
        assert rows[0][key] == rows[1][key]
    assert info["left_lmr_pose_error"]["views"] == {"min": 3, "max": 3}


def test_run_eval_one_block_per_dataset(tiny_datasets, tmp_path):
    default, heldout = tiny_datasets
    settings = ["left_n3", "left_n8", "static_only", "left_lmr"]
    (heldout / "dataset.json").write_text(json.dumps({"rig_family_file": "held_out_family.json", "seed": 22}))
    results = run_eval(None, [default, heldout], settings=settings, progress=False)
    assert [b["data"] for b in results["datasets"]] == [str(default), str(heldout)]
    assert [b["rig_family_file"] for b in results["datasets"]] == [None, "held_out_family.json"]
    assert [b["seed"] for b in results["datasets"]] == [None, 22]  # the first has no dataset.json
    summary = accuracy_summary({"eval": results})  # what GET /model reports of a folder with these figures
    assert [(e["data"], e["rig_family_file"], e["seed"], e["scenes"]) for e in summary] == [
        (str(default), None, None, 1),
        (str(heldout), "held_out_family.json", 22, 1),
    ]
    for entry, (_, rows) in zip(summary, dataset_blocks(results), strict=True):
        assert list(entry["settings"]) == settings
        for setting, figures in entry["settings"].items():
            sgbm = next(r for r in rows if r["setting"] == setting and r["predictor"] == SGBM_NAME)
            assert figures["sgbm_mae_depth_m"] == sgbm["mae_depth_m"] and figures["model_mae_depth_m"] is None
    assert len(results["rows"]) == 2 * len(settings) * 3  # SGBM, empty, oracle per setting per dataset
    blocks = dataset_blocks(results)
    for (meta, rows), root in zip(blocks, (default, heldout), strict=True):
        assert {r["data"] for r in rows} == {str(root)} and meta["scenes"] == 1
        assert list(meta["settings"]) == settings
        for setting in settings:
            assert [r["predictor"] for r in meta["settings"][setting]["rows"]] == [
                SGBM_NAME,
                EmptyPredictor.name,
                OraclePredictor.name,
            ]

        def row(setting, predictor, rows=rows):
            return next(r for r in rows if r["setting"] == setting and r["predictor"] == predictor)

        for predictor in (SGBM_NAME, EmptyPredictor.name, OraclePredictor.name):
            # static_only is scored at the head RGB-D target alone: the same pixels as left_lmr's head figure
            assert row("static_only", predictor)["mae_depth_m"] == row("left_lmr", predictor)["mae_depth_head_m"]
        assert row("left_lmr", OraclePredictor.name)["iou"] == 1.0
        assert row("left_lmr", OraclePredictor.name)["free_voxel_fp"] == 0.0
        empty, oracle = row("left_lmr", EmptyPredictor.name), row("left_lmr", OraclePredictor.name)
        assert oracle["mae_depth_m"] < 0.01 < empty["mae_depth_m"]
        assert empty["free_voxel_fp"] == 0.0 and empty["iou"] == 0.0
    heldout_meta = results["datasets"][1]
    assert heldout_meta["settings"]["left_n3"]["views"] == {"min": 2, "max": 2}
    assert heldout_meta["settings"]["left_n3"]["scenes_with_fewer_poses"] == ["scene_0000"]
    assert results["datasets"][0]["settings"]["left_n8"]["scenes_with_fewer_poses"] == []
    assert heldout_meta["settings"]["static_only"]["views"] == {"min": 2, "max": 2}

    write_results(results, tmp_path)
    saved = json.loads((tmp_path / "results.json").read_text())
    assert len(saved["rows"]) == len(results["rows"]) and len(saved["datasets"]) == 2
    text = (tmp_path / "results.md").read_text()
    assert text.count("\n### ") + text.startswith("### ") == 2
    assert f"### {heldout} (eval split, 1 scene; held out)" in text
    assert "1 of 1 scenes have fewer than 3 head poses: all their poses used" in text
    assert "Acceptance" not in text  # no model rows

    # a results.json of before several datasets: its rows join the first block
    old = {"rows": [{**results["rows"][0], "predictor": "older model"}]}
    old["rows"][0].pop("data")
    merged = merge_results(saved, [old])
    first_rows = dataset_blocks(merged)[0][1]
    assert first_rows[-1]["predictor"] == "older model"
    assert merged["datasets"][0]["settings"]["left_n3"]["rows"][-1]["predictor"] == "older model"

    with pytest.raises(DataError, match="named twice"):
        run_eval(None, [default, default], settings=["left_mid"], progress=False)


@pytest.mark.parametrize(
    "manifest",
    [
        {},
        {"int8": 3},
        {"int8": {"eval": 3}, "eval": [1]},
        {"int8": {"eval": {"rows": {"a": 1}, "datasets": 3}}},
        {"int8": {"eval": {"rows": [3, {"data": [1], "setting": {"x": 1}, "predictor": None}]}}},
        {"eval": {"rows": [{"data": "d"}], "datasets": [{"data": [1], "rig_family_file": 5}, 5]}},
    ],
)
def test_accuracy_summary_of_any_manifest_is_a_list_of_entries(manifest):
    """GET /model summarises whatever evaluations a loadable folder's manifest holds: malformed parts are left out,
    never raised on."""
    summary = accuracy_summary(manifest)
    assert isinstance(summary, list)
    for entry in summary:
        assert entry["rig_family_file"] is None and entry["seed"] is None and isinstance(entry["settings"], dict)
        json.dumps(entry)


def test_single_dataset_results_keep_their_shape(tiny_datasets):
    results = run_eval(None, tiny_datasets[0], settings=["left_mid"], progress=False)
    assert {"rows", "sample_spacing_m", "metric_voxel_size_m", "split"} <= set(results)
    assert [r["setting"] for r in results["rows"]] == ["left_mid"] * 3
    assert {"mae_depth_m", "mae_occluded_m", "free_space_fp", "iou", "free_voxel_fp"} <= set(results["rows"][0])
    # results of before: no "datasets", rows without "data": one table, no heading
    old = {k: v for k, v in results.items() if k != "datasets"}
    old["rows"] = [{k: v for k, v in r.items() if k not in ("data", "free_voxel_fp")} for r in results["rows"]]
    text = results_markdown(old)
    assert not text.startswith("###") and text.count("| OpenCV StereoSGBM") == 1


def test_summarize_pools_free_voxels_over_scenes():
    totals = Totals()
    totals.add("free_voxel_fp", 1.0, 10.0)
    totals.add("free_voxel_fp", 0.0, 30.0)
    assert summarize(totals)["free_voxel_fp"] == pytest.approx(1 / 40)


# ---------------------------------------------------------------- acceptance


def fake_row(data, setting, predictor, mae, occluded=None, head=None):
    return {
        "data": data,
        "setting": setting,
        "predictor": predictor,
        "mae_depth_m": mae / 1000,
        "mae_occluded_m": None if occluded is None else occluded / 1000,
        "mae_depth_head_m": None if head is None else head / 1000,
    }


def fake_results(heldout_lmr=12.0, occluded=14.0, pose_error=13.0, static=15.0, views=(20.0, 16.0, 12.0, 11.0, 10.0)):
    """Two datasets in mm: in distribution (model 3-view 10, SGBM 20 with occluded 30, head target 12) and held out."""
    rows = []
    for data, lmr, sgbm in (("in", 10.0, 20.0), ("out", heldout_lmr, 22.0)):
        rows += [
            fake_row(data, "left_lmr", MODEL_NAME, lmr, occluded, head=12.0),
            fake_row(data, "left_lmr", SGBM_NAME, sgbm, 30.0, head=25.0),
            fake_row(data, "left_lmr_pose_error", MODEL_NAME, pose_error * lmr / 10.0),
            fake_row(data, "static_only", MODEL_NAME, static),
        ]
        rows += [fake_row(data, f"left_n{n}", MODEL_NAME, v) for n, v in zip((1, 2, 3, 5, 8), views, strict=True)]
    return {"rows": rows, "datasets": [{"data": "in"}, {"data": "out"}]}


def verdicts(results) -> dict[str, list[str]]:
    """Line topic -> the verdicts (PASS / FAIL / N/A) of its lines, in block order."""
    topics = {
        "held-out": "held-out / in-distribution",
        "sgbm": "needs model < SGBM",
        "occluded": "occluded-surface",
        "pose": "pose error",
        "static": "static_only",
        "monotone": "more views",
    }
    out = {key: [] for key in topics}
    for line in acceptance_lines(results):
        key = next(k for k, text in topics.items() if text in line)
        out[key].append(line.split()[0])
    return out


def test_acceptance_lines_each_check():
    ok = dict(heldout_lmr=10.5, occluded=14.0, pose_error=11.0, static=14.9, views=(20.0, 16.0, 12.0, 11.0, 10.0))
    assert verdicts(fake_results(**ok)) == {
        "held-out": ["PASS"],  # 10.5 / 10 = 1.05 <= 1.25
        "sgbm": ["PASS", "PASS"],  # 10 < 20, 10.5 < 22
        "occluded": ["PASS", "PASS"],  # 14 <= 0.7 x 30 = 21
        "pose": ["PASS", "PASS"],  # 11 / 10 = 1.10 <= 1.15
        "static": ["PASS", "PASS"],  # 14.9 <= 1.25 x 12 = 15 (the head target, not the 10 mm of all targets)
        "monotone": ["PASS", "PASS"],
    }
    assert verdicts(fake_results(**{**ok, "heldout_lmr": 12.4}))["held-out"] == ["PASS"]  # 1.24 <= 1.25
    assert verdicts(fake_results(**{**ok, "heldout_lmr": 12.6}))["held-out"] == ["FAIL"]  # 1.26 > 1.25
    stricter = acceptance_lines(fake_results(**{**ok, "heldout_lmr": 11.5}), {"held_out_ratio_max": 1.1})
    assert [line for line in stricter if "held-out" in line][0].startswith("FAIL")  # 1.15 > 1.1
    assert verdicts(fake_results(**{**ok, "heldout_lmr": 23.0}))["sgbm"] == ["PASS", "FAIL"]
    assert verdicts(fake_results(**{**ok, "occluded": 21.5}))["occluded"] == ["FAIL", "FAIL"]
    assert verdicts(fake_results(**{**ok, "pose_error": 11.6}))["pose"] == ["FAIL", "FAIL"]  # 1.16 > 1.15
    assert verdicts(fake_results(**{**ok, "static": 15.1}))["static"] == ["FAIL", "FAIL"]
    # 12.0 -> 12.29 at 5 views is within 0.3 mm; 12.0 -> 12.31 is not
    assert verdicts(fake_results(**{**ok, "views": (20.0, 16.0, 12.0, 12.29, 10.0)}))["monotone"] == ["PASS"] * 2
    assert verdicts(fake_results(**{**ok, "views": (20.0, 16.0, 12.0, 12.31, 10.0)}))["monotone"] == ["FAIL"] * 2
    lines = acceptance_lines(fake_results(**ok))
    assert all(line.split()[1] in ("in:", "out:") for line in lines)
    assert any("1: 20.00 -> 2: 16.00 -> 3: 12.00 -> 5: 11.00 -> 8: 10.00" in line for line in lines)


def test_acceptance_lines_compare_a_held_out_set_with_its_in_family_twin():
    """A block with an earlier block's seed and scene names but another rig family file holds the same scenes
    through other rigs: its 3-view MAE is compared with that block's as well as with the first block's."""
    results = fake_results(heldout_lmr=20.0)  # 2.0x the first block's 10 mm
    results["rows"] += [{**r, "data": "twin"} for r in fake_results(heldout_lmr=17.0)["rows"] if r["data"] == "out"]
    scenes = ["scene_0020", "scene_0021"]
    results["datasets"] = [
        {"data": "in", "seed": 0, "scene_names": scenes, "rig_family_file": None},
        {"data": "twin", "seed": 22, "scene_names": scenes, "rig_family_file": "family.json"},
        {"data": "out", "seed": 22, "scene_names": scenes, "rig_family_file": "held_out.json"},
    ]
    ratios = [line for line in acceptance_lines(results) if "held-out /" in line]
    assert [line.split()[:2] for line in ratios] == [["FAIL", "twin:"], ["FAIL", "out:"], ["PASS", "out:"]]
    assert "the same scenes through other rigs (twin)" in ratios[2] and "= 1.18;" in ratios[2]  # 20 / 17
    for other in ({"seed": 23}, {"scene_names": scenes[:1]}, {"rig_family_file": "family.json"}, {"seed": None}):
        results["datasets"][2] = {**results["datasets"][2], **other}
        results["datasets"][1]["seed"] = 22 if other != {"seed": None} else None
        assert len([line for line in acceptance_lines(results) if "held-out /" in line]) == 2  # no twin


def test_acceptance_lines_need_their_settings():
    results = fake_results()
    results["rows"] = [r for r in results["rows"] if r["setting"] in ("left_lmr",)]
    v = verdicts(results)
    assert v["pose"] == v["static"] == v["monotone"] == [] and v["sgbm"] == ["PASS", "PASS"]
    # left_n3 stands in for left_lmr (the same poses), missing figures read N/A
    results = fake_results()  # model left_n3: 12 mm in both blocks; pose error 13 and 15.6 mm
    results["rows"] = [r for r in results["rows"] if not (r["setting"] == "left_lmr" and r["predictor"] == MODEL_NAME)]
    for r in results["rows"]:
        r["setting"] = "left_n3" if r["setting"] == "left_lmr" else r["setting"]
    v = verdicts(results)
    assert v["pose"] == ["PASS", "FAIL"] and v["monotone"] == ["PASS", "PASS"]
    assert v["static"] == ["N/A", "N/A"]  # no head-target figure for left_n3's model row here
    assert acceptance_lines({"rows": []}) == []
    # a figure that is missing (None in results.json) reads N/A
    rows = [
        {**fake_row(None, "left_n1", MODEL_NAME, 1.0), "mae_depth_m": None},
        fake_row(None, "left_n2", MODEL_NAME, 1.0),
    ]
    (line,) = acceptance_lines({"rows": rows})
    assert line.startswith("N/A  results: more views") and "1: - -> 2: 1.00 (" in line


def test_markdown_prints_acceptance_after_the_tables():
    results = fake_results()
    for r in results["rows"]:
        for key in ("iou", "free_voxel_fp", "free_space_fp", "psnr", "chamfer_m", "completeness"):
            r.setdefault(key, None)
        r["occluded_voxel_recall"] = None
    results.update(sample_spacing_m=0.005, metric_voxel_size_m=0.01)
    text = results_markdown(results)
    assert text.index("### out") < text.index("Acceptance:") and "PASS in:" in text


def test_a_recorded_scene_without_ground_truth_gets_its_depth_figures(tiny_datasets, tmp_path):
    recorded = tmp_path / "recorded"
    shutil.copytree(tiny_datasets[0], recorded)
    (recorded / "scene_0000" / "occupancy.npz").unlink()
    with_gt = run_eval(None, tiny_datasets[0], settings=["left_lmr"], progress=False)
    without = run_eval(None, recorded, settings=["left_lmr"], progress=False)
    rows = {(r["predictor"]): r for r in without["rows"]}
    rows_gt = {(r["predictor"]): r for r in with_gt["rows"]}
    for name in (SGBM_NAME, EmptyPredictor.name):
        assert rows[name]["scenes"] == 1
        assert rows[name]["mae_depth_m"] == rows_gt[name]["mae_depth_m"]  # the depth maps alone decide it
        assert np.isnan(rows[name]["iou"]) and np.isnan(rows[name]["occluded_voxel_recall"])
    assert rows[OraclePredictor.name]["scenes"] == 0 and np.isnan(rows[OraclePredictor.name]["mae_depth_m"])
    assert "| GT occupancy (oracle)" in results_markdown(without)
