"""The own-rig workflow of docs/own_rig.md, end to end on a small example, through the `occupancy` command:
(a) the example rig file, (b) its simulated twin, (c) scenes in the scene-folder format without 3-D ground truth,
as a robot records them, (d) training on both, (e) the evaluation of the recorded scenes (depth maps only), the
export, and the exported folder served by the engine. The network is the tiny config, so that it fits the suite;
`--init` from the shipped model is tested in tests/test_training.py."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from occupancy.data import Scene, setting_cameras
from occupancy.engine import OccupancyEngine, SourceView
from occupancy.model_files import load_manifest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE_RIG = ROOT / "docs" / "examples" / "my_rig.json"


def occupancy(*args: str) -> None:
    """The `occupancy` command as a user runs it, in its own process (training sets process-wide float modes)."""
    subprocess.run([sys.executable, "-m", "occupancy_cli", *args], check=True, timeout=600, capture_output=True)


def test_own_rig_from_rig_file_to_served_model(tmp_path):
    pytest.importorskip("pybullet")
    twin = tmp_path / "my_twin"
    occupancy("simulate", "--rig", str(EXAMPLE_RIG), "--out", str(twin), "--scenes", "2", "--seed", "5",
              "--workers", "1")  # fmt: skip
    recorded = tmp_path / "my_scenes"  # what a robot records: no occupancy.npz, no seg/, depth at RGB-D cameras only

    def unrecorded(folder: str, names: list[str]) -> list[str]:
        depth = Path(folder).name == "depth"
        return [n for n in names if n in ("occupancy.npz", "seg") or (depth and n.startswith("eye_"))]

    for name in ("scene_0000", "scene_0001"):
        shutil.copytree(twin / name, recorded / name, ignore=unrecorded)
    assert not list(recorded.glob("*/depth/eye_*")) and list(recorded.glob("*/rgb/eye_*"))
    (recorded / "split.json").write_text(json.dumps({"train": ["scene_0000"], "eval": ["scene_0001"]}))
    scene = Scene.load(recorded / "scene_0001")
    assert not scene.has_ground_truth

    runs = tmp_path / "runs"
    occupancy("train", "--config", "tiny", "--data", str(twin), str(recorded), "--out", str(runs), "--steps", "2")
    reports = tmp_path / "reports"
    occupancy("eval", "--model", str(runs / "model.pt"), "--data", str(recorded), "--no-progress", "--no-psnr",
              "--out", str(reports))  # fmt: skip
    results_file = reports / "results.json"
    results = json.loads(results_file.read_text())
    rows = {r["setting"]: r for r in results["rows"] if r["predictor"] == "model"}
    assert set(rows) == {"left_mid", "stereo_mid", "left_lmr"}
    lmr = rows["left_lmr"]
    assert lmr["scenes"] == 1 and np.isfinite(lmr["mae_depth_m"])
    assert lmr["iou"] is None  # no 3-D ground truth: depth figures only (NaN is null in the file)
    assert lmr["mae_occluded_m"] is None  # the eyes' depth is not recorded: what they see is not known
    assert lmr["psnr"] is None and results["psnr"] is False  # --no-psnr: no colour renders, and it says so

    served = tmp_path / "models" / "my_rig"
    occupancy("export", "--model", str(runs / "model.pt"), "--out", str(served), "--eval", str(results_file))
    assert load_manifest(served)["eval"]
    engine = OccupancyEngine(served, precision="fp32")
    names = setting_cameras(scene, "left_lmr")
    encoded = engine.encode([SourceView(scene.rgb(n), scene.camera(n)) for n in names])
    voxels = engine.voxels(encoded, voxel_size=0.02)
    assert voxels.state.shape == (30, 40, 15)
