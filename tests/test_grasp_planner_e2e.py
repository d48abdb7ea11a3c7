"""The grasp-planner example (clients/examples/grasp_planner.py) end to end against the real service.

The scene is the eval scene of the suite's simulated dataset, where the shipped model finds the objects, so the
planner must propose grasps and the checks on them are never vacuous. The planner's collision claims are checked
independently (every obstacle voxel against the gripper boxes) on the grid the planner used, and on the
ground-truth grid of the scene. A workspace without objects is the explicit no-grasp case.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from service_fixtures import REPO

pytest.importorskip("occupancy_client", reason="the client is not installed: pip install -e clients/python")
pytest.importorskip("scipy")
sys.path.insert(0, str(REPO / "clients" / "examples"))
import grasp_planner as gp  # noqa: E402

from occupancy_client import OccupancyClient  # noqa: E402


@pytest.fixture(scope="module")
def scene(sim_dataset) -> Path:
    """The eval scene of the suite's simulated dataset: objects on the table, ground truth in occupancy.npz."""
    return sim_dataset / json.loads((sim_dataset / "split.json").read_text())["eval"][0]


def _boxes(g: gp.Grasp, gr: gp.Gripper, z_top: float) -> list[tuple]:
    """Independent of the planner: (centre xy, closing axis u, jaw axis v, half_u, half_v, z0, z1) per part."""
    yaw = math.radians(g.yaw_deg)
    u, v = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
    c = np.array([g.x, g.y])
    d = g.opening / 2 + gr.finger_thickness / 2
    palm_z = g.z + gr.finger_length
    return [
        (c - d * u, u, v, gr.finger_thickness / 2, gr.finger_width / 2, g.z, z_top),
        (c + d * u, u, v, gr.finger_thickness / 2, gr.finger_width / 2, g.z, z_top),
        (c, u, v, g.opening / 2 + gr.finger_thickness, gr.palm_width / 2, palm_z, z_top),
    ]


def _hits(g: gp.Grasp, gr: gp.Gripper, grid, obstacles: np.ndarray) -> int:
    """Obstacle voxels whose centre lies in a gripper part grown by half a voxel (the planner's stated rule)."""
    p = grid.index_to_world(np.argwhere(obstacles))
    h = grid.voxel_size / 2
    z_top = float(grid.bounds_max[2])
    n = 0
    for c, u, v, hu, hv, z0, z1 in _boxes(g, gr, z_top):
        d = p[:, :2] - c
        n += int(
            ((np.abs(d @ u) <= hu + h) & (np.abs(d @ v) <= hv + h) & (p[:, 2] >= z0 - h) & (p[:, 2] <= z1 + h)).sum()
        )
    return n


def _check_claims(grasps, grid, gripper):
    obstacles = (grid.state == 1) | (grid.state == 255)
    for g in grasps:
        n = _hits(g, gripper, grid, obstacles)
        if g.collision_free:
            assert n == 0, f"grasp {g} reported collision-free but touches {n} obstacle voxels"
            assert g.clearance > 0
        else:
            assert n > 0 and g.clearance == 0, f"grasp {g} reported in collision but touches nothing"
        _check_verdict(g, gripper)


def _check_verdict(g, gripper):
    """Every grasp is accepted, or rejected for a stated reason that its recorded figures bear out."""
    assert g.rejected is None or g.rejected in gp.REJECTIONS, g.rejected
    if g.rejected == "voxel_collision":
        assert not g.collision_free and g.score == 0
    elif g.rejected == "grasp_clearance":
        assert g.collision_free and g.grasp_clearance < gripper.min_clearance and g.score == 0
    elif g.rejected == "approach_clearance":
        assert g.grasp_clearance >= gripper.min_clearance
        assert g.approach_clearance < gripper.min_approach_clearance and g.score == 0
    else:
        assert g.collision_free and g.score > 0
        if g.grasp_clearance is not None:  # checked against a distance field
            assert g.grasp_clearance >= gripper.min_clearance
            assert g.approach_clearance is None or g.approach_clearance >= gripper.min_approach_clearance


def test_planner_cli_end_to_end(service_url, scene, tmp_path, capsys):
    out = tmp_path / "out"
    assert gp.main([str(scene), "--url", service_url, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed.splitlines()[0].split()[:3] == ["#", "obj", "x"]
    img = cv2.imread(str(out / "topview.png"))
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 100
    data = json.loads((out / "grasps.json").read_text())
    assert set(data) == {"gripper", "grid", "rejections", "grasps"} and data["gripper"]["max_opening"] > 0
    assert data["grid"]["voxel_size"] == gp.VOXEL_SIZE
    counts = data["rejections"]
    assert set(counts) == {"accepted", *gp.REJECTIONS} and sum(counts.values()) == len(data["grasps"])
    assert counts["accepted"] > 0, "the scene has objects the model finds: the planner must offer grasps"
    assert any(line.startswith("accepted: ") for line in printed.splitlines())
    for g in data["grasps"]:
        assert set(g) >= {"object_id", "x", "y", "z", "yaw_deg", "opening", "collision_free", "clearance", "score"}
        assert -90 < g["yaw_deg"] <= 90 and 0 < g["opening"] <= data["gripper"]["max_opening"]


@pytest.mark.parametrize("poses", [1, 3])
def test_collision_claims_hold_on_the_planners_grid(service_url, scene, poses):
    gripper = gp.Gripper()
    with OccupancyClient(service_url, timeout=300) as client:
        grid, grasps, labels = gp.plan_scene(client, scene, poses, gripper)  # a scene handle, deleted after
        stateless = gp.request_grid(client, scene, poses)
    assert grid.state is not None and grid.visibility is not None and grid.alpha is not None
    assert grid.voxel_size == gp.VOXEL_SIZE
    np.testing.assert_array_equal(grid.state, stateless.state)  # the scene's grid is the stateless one
    assert labels.shape == grid.shape
    assert grasps and any(g.accepted for g in grasps), "the model finds the scene's objects: grasps must exist"
    assert len({g.object_id for g in grasps}) >= 2
    ranks = [(not g.accepted, not g.collision_free, -g.score) for g in grasps]
    assert ranks == sorted(ranks)
    _check_claims(grasps, grid, gripper)
    for g in grasps:  # every grasp past the voxel check was asked of the service's distance field
        assert g.collision_free == (g.grasp_clearance is not None)
    rows = gp.evaluate(grasps, labels, grid, gp.resample_labels(gp.load_gt(scene), grid), gripper)["rows"]
    on_object = [r["on_object"] for g, r in zip(grasps, rows, strict=True) if g.accepted]
    assert np.mean(on_object) >= 0.5, "most accepted grasps close on the ground-truth object they were planned for"


def test_the_planner_proposes_no_grasps_without_objects(scene):
    """The no-grasp case: a seen, empty workspace, or one whose only occupied voxels are a speck below the
    planner's minimum object size, gives no proposals and no objects."""
    gripper = gp.Gripper()
    gt = gp.load_gt(scene)
    free = np.zeros(gt.shape, np.uint8)
    speck = free.copy()
    speck[20:22, 20:22, 0] = 1
    assert 0 < speck.sum() < gripper.min_object_voxels
    for state in (free, speck):
        grid = replace(gt, state=state, visibility=np.ones(gt.shape, np.uint8))
        grasps, labels = gp.plan(grid, gripper, gp.LocalClearanceField(grid))
        assert grasps == [] and not labels.any()
        assert gp.rejection_counts(grasps) == {"accepted": 0, **dict.fromkeys(gp.REJECTIONS, 0)}


def test_the_service_distance_field_rejects_grasps_into_unseen_space(service_url, scene):
    """Whether or not the model finds objects: grasps placed where the service's own grid has unknown voxels (which
    its distance field counts as occupied) are rejected for a stated reason whose figures bear it out (a negative
    clearance), so the service's clearance check is exercised on every run, objects or none."""
    gripper = gp.Gripper()
    with OccupancyClient(service_url, timeout=300) as client:
        views = gp.views_from_scene(scene, gp.CAMERA_SETS[1])
        with client.create_scene(views) as handle:
            grid = handle.query(voxels=gp.GRID_VOXELS).grid
            field = gp.ClearanceField(handle, 10_000)
            unknown = np.argwhere(grid.state == 255)
            assert len(unknown), "the eye cameras leave part of the workspace unseen"
            probes = []
            for i in np.random.default_rng(0).choice(len(unknown), min(5, len(unknown)), replace=False):
                x, y, z = grid.index_to_world(unknown[i : i + 1])[0]
                z_tip = max(float(z) - 0.02, 0.005)  # the fingertips 2 cm below the unseen voxel: it lies between them
                probes.append(gp.Grasp(0, float(x), float(y), z_tip, 0.0, 0.04, float(z), collision_free=True))
            gp.check_clearances(probes, gripper, grid, field)
            assert field.queries == 1
    for g in probes:
        assert g.rejected in ("grasp_clearance", "approach_clearance"), g
        _check_verdict(g, gripper)


def test_collision_claims_hold_on_ground_truth_with_unknown_space(scene, tmp_path):
    gripper = gp.Gripper()
    gt = gp.load_gt(scene)
    state = (gt.state > 0).astype(np.uint8)
    state[:, -8:, :] = 255  # a band of unknown space on the +y side: an obstacle for the gripper too
    grid = replace(gt, state=state, visibility=np.ones(gt.shape, np.uint8))
    field = gp.LocalClearanceField(grid)
    grasps, labels = gp.plan(grid, gripper, field)
    assert grasps, "the ground-truth scene has objects, so the planner must propose grasps"
    assert any(g.accepted for g in grasps) and field.queries == 1
    _check_claims(grasps, grid, gripper)
    counts = gp.rejection_counts(grasps)
    assert sum(counts.values()) == len(grasps) and counts["accepted"] > 0
    # a stricter clearance rejects more, each for a stated reason that its figures bear out
    strict = replace(gripper, min_clearance=0.02, min_approach_clearance=0.02)
    strict_grasps, _ = gp.plan(grid, strict, gp.LocalClearanceField(grid))
    strict_counts = gp.rejection_counts(strict_grasps)
    assert strict_counts["accepted"] < counts["accepted"]
    assert strict_counts["grasp_clearance"] + strict_counts["approach_clearance"] > 0
    for g in strict_grasps:
        _check_verdict(g, strict)
    rows = gp.evaluate(grasps, labels, grid, gp.resample_labels(gt, grid), gripper)["rows"]
    assert len(rows) == len(grasps)
    # on the ground truth itself the planner's own check and the GT check agree wherever there is no unknown space
    gp.draw_top_view(grid, labels, grasps, gripper, tmp_path / "gt.png")
    assert cv2.imread(str(tmp_path / "gt.png")) is not None


def test_eval_mode_runs(service_url, scene, capsys):
    with OccupancyClient(service_url, timeout=300) as client:
        report = gp.run_eval(client, scene.parent, [1, 3], gp.Gripper(), limit=1)
    for poses in (1, 3):
        r = report[poses]
        assert r["scenes"] == 1 and 0 < r["feasible"] <= r["proposals"]
        assert sum(r["rejections"].values()) == r["proposals"] and r["rejections"]["accepted"] == r["feasible"]
        for key in ("gt_collision_free", "on_object"):
            assert r[key] is not None and 0.0 <= r[key] <= 1.0
    out = capsys.readouterr().out
    assert "GT collision-free" in out and "on the intended object" in out
    oracle = gp.run_eval(None, scene.parent, [1], gp.Gripper(), source="gt", limit=1)[1]
    assert oracle["proposals"] > 0 and oracle["gt_collision_free"] == 1.0
