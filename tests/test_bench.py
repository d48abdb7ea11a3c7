"""`occupancy bench` on datasets of any size and rig: its scene choice, its request on a foreign rig, and one real
run on a one-scene dataset."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys

import pytest
from test_evaluate import write_tiny_dataset

from occupancy.bench import DEPTH_SIZE, bench_scenes, request_cameras
from occupancy.data import DataError, load_dataset
from occupancy.model_files import DEFAULT_MODEL_DIR


def test_a_dataset_without_eval_scenes_benches_its_other_scenes(tmp_path):
    root = write_tiny_dataset(tmp_path / "d", num_poses=3)
    (root / "split.json").write_text(json.dumps({"train": ["scene_0000"], "eval": []}))
    scenes, source = bench_scenes(str(root), tmp_path / "work")
    assert [s.root.name for s in scenes] == ["scene_0000"]
    assert "all scenes" in source


def test_an_empty_dataset_says_what_the_bench_needs(tmp_path):
    root = write_tiny_dataset(tmp_path / "d", num_poses=3)
    (root / "split.json").write_text(json.dumps({"train": [], "eval": []}))
    with pytest.raises(DataError, match="lists no scene; occupancy bench needs at least one"):
        bench_scenes(str(root), tmp_path / "work")


def test_the_request_on_the_simulated_rig_and_on_any_other(tmp_path):
    root = write_tiny_dataset(tmp_path / "d", num_poses=3)
    scene = load_dataset(root, "eval")[0]
    names, depth_cam = request_cameras(scene)
    assert names == ["eye_left_02", "eye_left_01", "eye_left_00"]  # left_lmr: left, mid, right head pose
    assert depth_cam.name == "head_rgbd_01"
    for name, c in list(scene.cameras.items()):  # the same cameras under a role the simulated rig does not have
        scene.cameras[name] = dataclasses.replace(c, role="other")
    names, depth_cam = request_cameras(scene)
    assert names == sorted(scene.cameras)[:3]
    assert (depth_cam.width, depth_cam.height) == DEPTH_SIZE


def test_bench_runs_on_a_one_scene_dataset(tmp_path):
    root = write_tiny_dataset(tmp_path / "d", num_poses=3)
    cmd = [sys.executable, "-m", "occupancy_cli", "bench", "--data", str(root), "--runs", "1", "--threads", "2"]
    out = subprocess.run([*cmd, "--against", str(DEFAULT_MODEL_DIR)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert re.search(r"^standard request, fast path \(1 runs, after \d+ warm-up requests\):$", out.stdout, re.M)
    assert "no other scene to vary the request over" in out.stdout
    assert "V=8 minus V=1" in out.stdout
    alone = re.search(
        r"the depth map alone, in turn \(1 pairs; .*as served .* (\d+) MLP points; .* (\d+) points;", out.stdout
    )
    assert alone and int(alone[1]) <= int(alone[2])  # as served, at most every pixel's MLP points
    rates = re.findall(r"^matmul \(2048x2048 fp32.*at the (start|end): (\d+) GFLOP/s$", out.stdout, re.M)
    assert [where for where, _ in rates] == ["start", "end"] and all(int(rate) > 0 for _, rate in rates)
    # the shipped model has a density head: the bench pairs it with its teacher, fast and reference
    assert "in turn with the renderer MLP's own density (the head's teacher), 1 pairs:" in out.stdout
    assert "density from the renderer MLP; fast path MLP in " in out.stdout
    assert "density from the density head;" in out.stdout
    # --against: the same request served by another folder (here the same one) in turn, every stage
    manifest = json.loads((DEFAULT_MODEL_DIR / "manifest.json").read_text())
    assert f"in turn with {manifest['name']} {manifest['version']} from {DEFAULT_MODEL_DIR}" in out.stdout
    for stage in ("encoder", "depth", "total"):
        assert f"    {stage:11s} this median " in out.stdout and "other / this" in out.stdout, stage
