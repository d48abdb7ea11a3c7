"""Evaluation metrics: the paper's depth protocol plus 3-D metrics that only simulation allows.

Depth maps are z-depth (H, W) float metres; occupancy grids are bool (nx, ny, nz) on a WorkspaceGrid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from occupancy.camera import Camera
from occupancy.grid import WorkspaceGrid

OBJECT_MIN_HEIGHT_M = 0.01  # sensor points at least this far above the table top count as objects


def sensor_masks(camera: Camera, depth_m: np.ndarray, workspace: WorkspaceGrid) -> dict[str, np.ndarray]:
    """Pixel masks (H, W) bool of a sensor depth map.

    object: back-projected point inside the workspace and >= 1 cm above the table (the paper's validity mask);
    table: point on the table top (below 1 cm) inside the workspace footprint.
    """
    uv = camera.pixel_grid()
    d = depth_m.reshape(-1)
    finite = np.isfinite(d)
    pts = np.full((len(d), 3), np.nan)
    pts[finite] = camera.backproject(uv[finite], d[finite])
    inside = np.zeros(len(d), bool)
    inside[finite] = workspace.contains(pts[finite])
    high = np.zeros(len(d), bool)
    high[finite] = pts[finite, 2] >= OBJECT_MIN_HEIGHT_M
    shape = depth_m.shape
    return {
        "object": (inside & high).reshape(shape),
        "table": (inside & ~high).reshape(shape),
        "points": pts.reshape(*shape, 3),
    }


def depth_with_no_hit_rule(pred_depth_m: np.ndarray, exit_depth_m: np.ndarray) -> np.ndarray:
    """Replace no-hit pixels (NaN) by the depth where the ray leaves the workspace, so misses are penalised."""
    return np.where(np.isfinite(pred_depth_m), pred_depth_m, exit_depth_m)


def depth_mae(pred_depth_m: np.ndarray, exit_depth_m: np.ndarray, sensor_depth_m: np.ndarray, mask: np.ndarray):
    """Mean |pred - sensor| (m) over `mask`, with the no-hit rule; NaN for an empty mask."""
    if not mask.any():
        return float("nan")
    pred = depth_with_no_hit_rule(pred_depth_m, exit_depth_m)
    return float(np.mean(np.abs(pred[mask] - sensor_depth_m[mask])))


def free_space_false_positive_rate(camera: Camera, pred_depth_m: np.ndarray, table_mask: np.ndarray) -> float:
    """Among pixels whose sensor sees the bare table, the share where the prediction hits >= 1 cm above the table."""
    if not table_mask.any():
        return float("nan")
    d = pred_depth_m[table_mask]
    hit = np.isfinite(d)
    if not hit.any():
        return 0.0
    pts = camera.backproject(camera.pixel_grid()[table_mask.reshape(-1)][hit], d[hit])
    return float(np.sum(pts[:, 2] >= OBJECT_MIN_HEIGHT_M) / table_mask.sum())


def source_view_count(points_world: np.ndarray, sources: list[tuple[Camera, np.ndarray]], tol_m: float) -> np.ndarray:
    """(N,) int: how many source views see each point (in the image and not behind its depth + tol).

    sources: (camera, sensor z-depth (H, W)) pairs.
    """
    count = np.zeros(len(points_world), int)
    for cam, depth in sources:
        d, z, inside = cam.sample_nearest(depth, points_world)
        count += inside & (z <= np.where(np.isfinite(d), d, np.inf) + tol_m)
    return count


def visible_from_sources(
    points_world: np.ndarray, sources: list[tuple[Camera, np.ndarray]], tol_m: float
) -> np.ndarray:
    """(N,) bool: the point is seen by at least one source view (`source_view_count` > 0)."""
    return source_view_count(points_world, sources, tol_m) > 0


def iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """Intersection over union of the occupied voxels: |pred & gt| / |pred | gt| over the whole grid (in `occupancy
    eval` the 1 cm workspace grid of the scene's GT occupancy, occupancy.npz `labels` > 0); 1.0 when both are empty.
    """
    union = np.logical_or(pred, gt).sum()
    return float(np.logical_and(pred, gt).sum() / union) if union else 1.0


def free_voxel_false_positive_rate(pred: np.ndarray, gt: np.ndarray) -> float:
    """Free-space false positives in 3-D: the share of ground-truth-free voxels (`~gt`, seen by the sources or not)
    that `pred` marks occupied, |pred & ~gt| / |~gt|, over the whole grid (in `occupancy eval` the 1 cm workspace
    grid of the GT occupancy); NaN when no voxel is free. The pixel-based `free_space_false_positive_rate` counts
    instead, among a target camera's pixels that see the bare table, those where the prediction hits above it."""
    free = ~np.asarray(gt, bool)
    n = int(free.sum())
    return float(np.logical_and(pred, free).sum() / n) if n else float("nan")


def chamfer_distance(pred: np.ndarray, gt: np.ndarray, grid: WorkspaceGrid) -> float:
    """Symmetric mean nearest-neighbour distance (m) between occupied voxel centres; NaN if either is empty."""
    p = grid.index_to_world(np.argwhere(pred))
    g = grid.index_to_world(np.argwhere(gt))
    if len(p) == 0 or len(g) == 0:
        return float("nan")
    d_pg = cKDTree(g).query(p)[0]
    d_gp = cKDTree(p).query(g)[0]
    return float(0.5 * (d_pg.mean() + d_gp.mean()))


def completeness(pred: np.ndarray, gt: np.ndarray, tolerance_voxels: int = 1) -> float:
    """Share of GT occupied voxels with a predicted occupied voxel within `tolerance_voxels` (chessboard)."""
    if not gt.any():
        return float("nan")
    near = ndimage.binary_dilation(pred, np.ones((3, 3, 3), bool), iterations=tolerance_voxels) if pred.any() else pred
    return float(np.logical_and(near, gt).sum() / gt.sum())


def surface_voxels(occupied: np.ndarray) -> np.ndarray:
    """Occupied voxels with at least one free 6-neighbour (bool, same shape)."""
    return occupied & ~ndimage.binary_erosion(occupied, border_value=0)


def psnr(pred_rgb: np.ndarray, target_rgb: np.ndarray) -> float:
    """PSNR (dB) of colours in [0, 1]."""
    mse = float(np.mean((pred_rgb.astype(np.float64) - target_rgb.astype(np.float64)) ** 2))
    return float(-10.0 * np.log10(max(mse, 1e-12)))


@dataclass(frozen=True)
class PairedChange:
    """Per-scene change of one model's depth MAE against another's on the same scenes (mm)."""

    mean_mm: float
    sd_mm: float
    se_mm: float
    lower: int
    scenes: int

    def __str__(self) -> str:
        return (
            f"mean {self.mean_mm:+.2f} mm, sd {self.sd_mm:.2f}, se {self.se_mm:.2f}, "
            f"lower in {self.lower} of {self.scenes}"
        )


def paired_change(base_m: np.ndarray, other_m: np.ndarray) -> PairedChange:
    """`other_m` against `base_m`, both (scenes,) depth MAE in m of the same scenes in the same order: mean,
    standard deviation and standard error of the differences, and in how many scenes `other_m` is lower."""
    base_m, other_m = np.asarray(base_m, dtype=np.float64), np.asarray(other_m, dtype=np.float64)
    if base_m.shape != other_m.shape or base_m.ndim != 1 or len(base_m) < 2:
        raise ValueError(
            f"paired_change needs two (scenes,) arrays of the same scenes, at least 2, got {base_m.shape} and "
            f"{other_m.shape}"
        )
    delta_mm = (other_m - base_m) * 1000.0
    sd = float(delta_mm.std(ddof=1))
    return PairedChange(
        float(delta_mm.mean()), sd, sd / float(np.sqrt(len(delta_mm))), int((delta_mm < 0).sum()), len(delta_mm)
    )
