"""Depth rendered from a voxel label grid with the paper's D rule: the ground-truth "oracle" depth.

Rays of a camera are marched through the workspace grid at `step` metres; each sample gets an opacity α from the
grid (nearest voxel: α = 1 if occupied; trilinear: α interpolated between voxel centres), and the depth D is the
z-depth of the first sample where the accumulated opacity 1 - Π(1 - α_j) reaches `threshold` (0.5). Samples sit
at t_near + k * step from where the ray enters the workspace box, so with nearest-voxel α the depth overshoots
the voxel boundary by step / 2 on average. The model's evaluation renders its predicted grid with the same rule.
"""

from __future__ import annotations

import numpy as np

from occupancy.camera import Camera
from occupancy.grid import WorkspaceGrid


def _alpha_nearest(occ: np.ndarray, grid: WorkspaceGrid, pts: np.ndarray) -> np.ndarray:
    idx, inside = grid.world_to_index(pts.reshape(-1, 3))
    a = np.zeros(len(idx), np.float32)
    i = idx[inside]
    a[inside] = occ[i[:, 0], i[:, 1], i[:, 2]]
    return a.reshape(pts.shape[:-1])


def _alpha_trilinear(occ: np.ndarray, grid: WorkspaceGrid, pts: np.ndarray) -> np.ndarray:
    """Trilinear interpolation between voxel centres, zero outside the grid."""
    f = (pts.reshape(-1, 3) - grid.origin) / grid.voxel_size - 0.5
    i0 = np.floor(f).astype(np.int64)
    w = f - i0
    shape = np.asarray(occ.shape)
    out = np.zeros(len(f), np.float32)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                i = i0 + np.array([dx, dy, dz])
                ok = np.all((i >= 0) & (i < shape), axis=1)
                wx = w[:, 0] if dx else 1 - w[:, 0]
                wy = w[:, 1] if dy else 1 - w[:, 1]
                wz = w[:, 2] if dz else 1 - w[:, 2]
                v = np.zeros(len(f), np.float32)
                v[ok] = occ[i[ok, 0], i[ok, 1], i[ok, 2]]
                out += (wx * wy * wz).astype(np.float32) * v
    return out.reshape(pts.shape[:-1])


def render_depth_from_labels(
    labels: np.ndarray,
    grid: WorkspaceGrid,
    camera: Camera,
    step: float = 0.005,
    mode: str = "nearest",
    threshold: float = 0.5,
    chunk: int = 4096,
) -> np.ndarray:
    """z-depth (H, W) float32 metres of the occupied part of `labels`, NaN where a ray never reaches `threshold`.

    labels: (nx, ny, nz) grid over `grid` (uint8 labels, bool, or float occupancy α in [0, 1]; > 0 labels count
    as occupied). mode: "nearest" or "trilinear" α lookup. step: sample spacing along the ray in metres.
    """
    occ = np.asarray(labels)
    occ = (occ > 0).astype(np.float32) if occ.dtype.kind in "biu" else np.clip(occ, 0, 1).astype(np.float32)
    if occ.shape != grid.shape:
        raise ValueError(f"labels have shape {occ.shape}, the grid {grid.shape}")
    alpha_fn = {"nearest": _alpha_nearest, "trilinear": _alpha_trilinear}[mode]
    origins, dirs, z_scale = camera.rays()
    t_near, t_far, hit = grid.ray_intersect(origins, dirs)
    depth = np.full(len(dirs), np.nan, np.float32)
    rays = np.nonzero(hit)[0]
    for start in range(0, len(rays), chunk):
        r = rays[start : start + chunk]
        n = int(np.ceil(np.max(t_far[r] - t_near[r]) / step)) + 1
        t = t_near[r, None] + step * np.arange(n)[None, :]  # (R, n)
        valid = t <= t_far[r, None]
        pts = origins[r, None, :] + t[..., None] * dirs[r, None, :]
        a = alpha_fn(occ, grid, pts) * valid
        opacity = 1.0 - np.cumprod(1.0 - a, axis=1)
        reached = opacity >= threshold
        first = np.argmax(reached, axis=1)
        ok = reached[np.arange(len(r)), first]
        depth[r[ok]] = (t[ok, first[ok]] * z_scale[r[ok]]).astype(np.float32)
    return depth.reshape(camera.height, camera.width)
