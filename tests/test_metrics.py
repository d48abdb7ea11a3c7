"""The evaluation metrics on hand-made cases, including the no-hit rule."""

import numpy as np
import pytest

from occupancy import metrics
from occupancy.camera import Camera
from occupancy.grid import WorkspaceGrid
from occupancy_client.protocol import look_at

WS = WorkspaceGrid((-0.3, -0.4, 0.0), (0.3, 0.4, 0.3), 0.01)


def test_no_hit_pixels_count_with_the_exit_depth():
    pred = np.array([[0.5, np.nan]])
    exit_depth = np.array([[0.9, 0.9]])
    sensor = np.array([[0.6, 0.7]])
    mask = np.ones((1, 2), bool)
    # |0.5 - 0.6| = 0.1 and the miss counts as |0.9 - 0.7| = 0.2
    assert metrics.depth_mae(pred, exit_depth, sensor, mask) == pytest.approx(0.15)
    assert np.isnan(metrics.depth_mae(pred, exit_depth, sensor, np.zeros((1, 2), bool)))


def test_iou_chamfer_completeness():
    a = np.zeros(WS.shape, bool)
    b = np.zeros(WS.shape, bool)
    a[10:20, 10:20, 0:5] = True
    b[10:20, 10:20, 0:5] = True
    assert metrics.iou(a, b) == 1.0 and metrics.chamfer_distance(a, b, WS) == 0.0
    b2 = np.zeros_like(b)
    b2[11:21, 10:20, 0:5] = True  # shifted by one voxel
    assert metrics.iou(a, b2) == pytest.approx(90 / 110)
    # only the two shifted end slabs are 1 cm away: (100 + 100) / 2 voxels... mean over 500 points each side
    assert metrics.chamfer_distance(a, b2, WS) == pytest.approx(0.01 * 50 / 500)
    assert metrics.completeness(a, b2, tolerance_voxels=1) == 1.0
    assert metrics.completeness(np.zeros_like(a), b2) == 0.0
    assert np.isnan(metrics.chamfer_distance(np.zeros_like(a), b2, WS))


def test_surface_voxels_of_a_solid_block():
    occ = np.zeros((5, 5, 5), bool)
    occ[1:4, 1:4, 1:4] = True
    surf = metrics.surface_voxels(occ)
    assert surf.sum() == 26 and not surf[2, 2, 2]


def _down_camera():
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    return Camera(K, 101, 101, look_at(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0]), up=(1.0, 0.0, 0.0)))


def test_sensor_masks_and_free_space_false_positives():
    cam = _down_camera()
    depth = np.full((101, 101), 1.0)  # the table top at z = 0
    depth[40:60, 40:60] = 0.9  # a 10 cm tall box
    masks = metrics.sensor_masks(cam, depth, WS)
    assert masks["object"][50, 50] and not masks["table"][50, 50]
    assert masks["table"][30, 30] and not masks["object"][30, 30] and not masks["table"][2, 2]
    pred = np.full_like(depth, np.nan)
    pred[25:35, 25:35] = 0.95  # a floater 5 cm above the table in 100 table pixels
    rate = metrics.free_space_false_positive_rate(cam, pred, masks["table"])
    assert rate == pytest.approx(100 / masks["table"].sum())
    assert metrics.free_space_false_positive_rate(cam, np.full_like(depth, np.nan), masks["table"]) == 0.0


def test_visibility_from_sources_respects_occlusion():
    cam = _down_camera()
    depth = np.full((101, 101), 1.0)
    depth[45:56, 45:56] = 0.8  # something 20 cm tall under the centre
    pts = np.array([[0.0, 0.0, 0.2], [0.0, 0.0, 0.05], [0.2, 0.2, 0.0]])
    seen = metrics.visible_from_sources(pts, [(cam, depth)], tol_m=0.01)
    assert seen.tolist() == [True, False, True]


def test_source_view_count_counts_each_view_that_sees_the_point():
    cam = _down_camera()
    clear = np.full((101, 101), 1.0)
    blocked = clear.copy()
    blocked[45:56, 45:56] = 0.8
    pts = np.array([[0.0, 0.0, 0.05], [0.2, 0.2, 0.0], [5.0, 5.0, 0.0]])  # under the block, beside it, outside
    count = metrics.source_view_count(pts, [(cam, clear), (cam, blocked), (cam, clear)], tol_m=0.01)
    assert count.tolist() == [2, 3, 0]


def test_psnr():
    assert metrics.psnr(np.full(10, 0.5), np.full(10, 0.6)) == pytest.approx(20.0)


def test_paired_change_of_depth_mae_per_scene():
    base = np.array([0.020, 0.030, 0.025, 0.040])
    other = base + np.array([-0.002, 0.001, -0.003, -0.004])
    change = metrics.paired_change(base, other)
    assert change.mean_mm == pytest.approx(-2.0)
    assert change.sd_mm == pytest.approx(np.std([-2.0, 1.0, -3.0, -4.0], ddof=1))
    assert change.se_mm == pytest.approx(change.sd_mm / 2.0)
    assert (change.lower, change.scenes) == (3, 4)
    assert str(change) == f"mean -2.00 mm, sd {change.sd_mm:.2f}, se {change.se_mm:.2f}, lower in 3 of 4"
    with pytest.raises(ValueError, match="same scenes"):
        metrics.paired_change(base, other[:3])
    with pytest.raises(ValueError, match="at least 2"):
        metrics.paired_change(base[:1], other[:1])
