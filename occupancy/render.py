"""Volume rendering along rays through the workspace box at a fixed sample spacing.

alpha = 1 - exp(-sigma) per sample, with no spacing factor (as MVSNeRF/IBRNet), so the sample spacing is a
property of the model and D depends on it. Colour composites with standard transmittance; the remaining
transmittance takes the empty-scene background. Depth follows the paper: D = min{z_i : sum_{j<=i} alpha_j >= 0.5}.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from occupancy.grid import WorkspaceGrid

DEPTH_THRESHOLD = 0.5


@dataclass
class RaySamples:
    """t: (R, S) distances along unit rays (m); valid: (R, S) inside the box; points: (R, S, 3) world."""

    t: torch.Tensor
    valid: torch.Tensor
    points: torch.Tensor
    t_exit: torch.Tensor


def sample_rays(
    origins: np.ndarray,
    dirs: np.ndarray,
    grid: WorkspaceGrid,
    spacing: float,
    jitter: torch.Generator | None = None,
    clip: WorkspaceGrid | None = None,
) -> RaySamples:
    """Samples at t_near + (k + offset) * spacing inside the box; offset 0.5, or U[0, 1) per ray when `jitter`.

    origins, dirs: (R, 3) world, dirs unit. Rays missing the box get no valid samples; t_exit (R,) is where the
    ray leaves the box (0 for misses). `clip`, a box inside `grid`'s, keeps only the samples within it (and those
    up to one step before it) without moving them: the same positions as without `clip`.
    """
    t_near, t_far, hit = grid.ray_intersect(origins, dirs)
    t_near = np.where(hit, t_near, 0.0)
    t_far = np.where(hit, t_far, 0.0)
    t_exit = t_far
    k_first = np.zeros(len(origins))
    if clip is not None:
        c_near, c_far, c_hit = clip.ray_intersect(origins, dirs)
        hit &= c_hit
        k_first = np.where(hit, np.floor(np.maximum(c_near - t_near, 0.0) / spacing), 0.0)
        t_far = np.where(hit, np.minimum(t_far, c_far + spacing), t_near)
    span = np.where(hit, t_far - t_near - k_first * spacing, 0.0)
    num = max(int(np.ceil(span.max(initial=0.0) / spacing)), 1)
    if jitter is None:
        offset = torch.full((len(origins), 1), 0.5)
    else:
        offset = torch.rand((len(origins), 1), generator=jitter)
    k = torch.from_numpy(k_first).float()[:, None] + torch.arange(num, dtype=torch.float32)[None]
    t = torch.from_numpy(t_near).float()[:, None] + (k + offset) * spacing
    valid = t < torch.from_numpy(t_far).float()[:, None]
    o = torch.from_numpy(origins).float()
    d = torch.from_numpy(dirs).float()
    points = o[:, None, :] + t[..., None] * d[:, None, :]
    return RaySamples(t, valid, points, torch.from_numpy(t_exit).float())


def composite(alpha: torch.Tensor, rgb: torch.Tensor, background: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """alpha (R, S), rgb (R, S, 3), background (R, 3) -> pixel colour (R, 3) and accumulated opacity (R,)."""
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha[:, :-1] + 1e-10], dim=1), dim=1)
    weights = alpha * trans
    opacity = weights.sum(1)
    color = (weights[..., None] * rgb).sum(1) + (1.0 - opacity)[:, None] * background
    return color, opacity


def depth_rule(
    alpha: torch.Tensor, t: torch.Tensor, threshold: float = DEPTH_THRESHOLD
) -> tuple[torch.Tensor, torch.Tensor]:
    """Paper's D: first t_i with cumulative alpha >= threshold.

    alpha, t: (R, S) (alpha 0 at invalid samples). Returns t_hit (R,) (NaN for no hit) and hit (R,) bool.
    """
    reached = torch.cumsum(alpha, dim=1) >= threshold
    hit = reached.any(dim=1)
    first = torch.argmax(reached.to(torch.uint8), dim=1)
    t_hit = torch.gather(t, 1, first[:, None]).squeeze(1)
    return torch.where(hit, t_hit, torch.full_like(t_hit, float("nan"))), hit


def render_rays(net, volume: torch.Tensor, samples: RaySamples, dirs: np.ndarray, background: torch.Tensor) -> dict:
    """Run the renderer MLP at the valid samples of `samples` and composite.

    Returns rgb (R, 3), opacity (R,), alpha (R, S) (0 at invalid samples).
    """
    flat_valid = samples.valid.reshape(-1)
    pts = samples.points.reshape(-1, 3)[flat_valid]
    d = torch.from_numpy(dirs).float()[:, None, :].expand_as(samples.points).reshape(-1, 3)[flat_valid]
    sigma, rgb = net.radiance(volume, pts, d)
    R, S = samples.valid.shape
    alpha = torch.zeros(R * S, dtype=torch.float32)
    color = torch.zeros(R * S, 3, dtype=torch.float32)
    alpha = alpha.masked_scatter(flat_valid, 1.0 - torch.exp(-sigma))
    color = color.masked_scatter(flat_valid[:, None].expand(-1, 3), rgb)
    alpha, color = alpha.view(R, S), color.view(R, S, 3)
    pixel, opacity = composite(alpha, color, background)
    return {"rgb": pixel, "opacity": opacity, "alpha": alpha}


ALPHA_SKIP = 1e-4  # ray marching skips space whose alpha stays below this


def occupied_box(alpha_grid: torch.Tensor, grid: WorkspaceGrid) -> WorkspaceGrid | None:
    """The box (one voxel margin, for trilinear support) around all voxels with alpha > ALPHA_SKIP; None if none."""
    idx = torch.nonzero(alpha_grid > ALPHA_SKIP)
    if len(idx) == 0:
        return None
    lo = np.maximum(idx.min(0).values.numpy() - 1, 0)
    hi = np.minimum(idx.max(0).values.numpy() + 2, np.asarray(grid.shape))
    return WorkspaceGrid(
        tuple(grid.origin + lo * grid.voxel_size), tuple(grid.origin + hi * grid.voxel_size), grid.voxel_size
    )


def march_alpha_grid(
    alpha_grid: torch.Tensor,
    grid: WorkspaceGrid,
    origins: np.ndarray,
    dirs: np.ndarray,
    spacing: float,
    chunk: int = 16384,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Depth by ray-marching a precomputed alpha grid (nx, ny, nz) with trilinear lookups and the D rule.

    origins, dirs: (R, 3) world, unit dirs; samples sit where `sample_rays` puts them in the grid's box, but only
    those inside the box around alpha > ALPHA_SKIP are looked up (space outside it is treated as alpha 0).
    Returns t_hit (R,) (NaN where D never reaches 0.5), hit (R,) bool, t_exit (R,) where rays leave the box.
    """
    volume = alpha_grid.float()[None, None]
    extent = torch.tensor(np.asarray(grid.shape) * grid.voxel_size, dtype=torch.float32)
    origin = torch.tensor(grid.origin, dtype=torch.float32)
    box = occupied_box(alpha_grid, grid)
    t_near, t_exit, hit_box = grid.ray_intersect(origins, dirs)
    t_exit = torch.from_numpy(np.where(hit_box, t_exit, 0.0)).float()
    t_hit = torch.full((len(origins),), float("nan"))
    hit = torch.zeros(len(origins), dtype=torch.bool)
    if box is None:
        return t_hit, hit, t_exit
    todo = np.flatnonzero(box.ray_intersect(origins, dirs)[2])
    for s in range(0, len(todo), chunk):
        rays = todo[s : s + chunk]
        samples = sample_rays(origins[rays], dirs[rays], grid, spacing, clip=box)
        pos = (samples.points - origin) / extent * 2.0 - 1.0
        look = torch.nn.functional.grid_sample(
            volume,
            pos.flip(-1).view(1, -1, 1, 1, 3),
            mode="bilinear",
            padding_mode="border",
            align_corners=False,
        ).view(samples.valid.shape)
        th, h = depth_rule(look * samples.valid, samples.t)
        t_hit[rays] = th
        hit[rays] = h
    return t_hit, hit, t_exit
