"""Volume rendering along rays through the workspace box at a fixed sample spacing.

alpha = 1 - exp(-sigma) per sample, with no spacing factor (as MVSNeRF/IBRNet), so the sample spacing is a
property of the model and D depends on it. Colour composites with standard transmittance; the remaining
transmittance takes the empty-scene background. Depth follows the paper: D = min{z_i : sum_{j<=i} alpha_j >= 0.5}.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage

from occupancy.grid import WorkspaceGrid
from occupancy.model.renderer import sample_points, thread_batches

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

    Returns rgb (R, 3), opacity (R,), alpha and sigma (R, S) (0 at invalid samples).
    """
    flat_valid = samples.valid.reshape(-1)
    pts = samples.points.reshape(-1, 3)[flat_valid]
    d = torch.from_numpy(dirs).float()[:, None, :].expand_as(samples.points).reshape(-1, 3)[flat_valid]
    sigma, rgb = net.radiance(volume, pts, d)
    R, S = samples.valid.shape
    sigma = torch.zeros(R * S, dtype=torch.float32).masked_scatter(flat_valid, sigma).view(R, S)
    color = torch.zeros(R * S, 3, dtype=torch.float32)
    color = color.masked_scatter(flat_valid[:, None].expand(-1, 3), rgb).view(R, S, 3)
    alpha = 1.0 - torch.exp(-sigma)
    pixel, opacity = composite(alpha, color, background)
    return {"rgb": pixel, "opacity": opacity, "alpha": alpha, "sigma": sigma}


ALPHA_SKIP = 1e-3  # ray marching counts space whose alpha stays below this as empty
CERTAIN_FREE, CERTAIN_OCCUPIED = 3e-2, 0.95  # neighbourhoods entirely below / above are settled: no MLP there


def settled_upsampling(coarse_alpha: torch.Tensor, fine_shape: tuple[int, int, int]) -> torch.Tensor:
    """(nx, ny, nz) bool on the 2x finer grid with the same origin: voxels whose trilinear upsampling reads 8
    coarse values (nx', ny', nz') that are all below CERTAIN_FREE or all above CERTAIN_OCCUPIED.

    A fine voxel i sits at coarse index i / 2 - 0.25, so it reads coarse voxels (i - 1) // 2 and the next one along
    each axis (clamped at the border, as grid_sample's border padding). There the upsampled alpha is as good as
    the field; every other fine voxel needs the MLP.
    """
    a = F.pad(coarse_alpha.float()[None, None], (1, 1, 1, 1, 1, 1), mode="replicate")
    hi = F.max_pool3d(a, 2, 1)[0, 0]
    lo = -F.max_pool3d(-a, 2, 1)[0, 0]
    block = (hi < CERTAIN_FREE) | (lo > CERTAIN_OCCUPIED)  # block b holds coarse voxels b - 1 and b
    index = [torch.div(torch.arange(n) - 1, 2, rounding_mode="floor") + 1 for n in fine_shape]
    return block[index[0][:, None, None], index[1][None, :, None], index[2][None, None, :]]


SKIP_MARGIN_VOXELS = 1.5 * np.sqrt(3)  # nearest lookup: within sqrt(3)/2 voxel; trilinear reads within sqrt(3)


def skip_samples(active: torch.Tensor, voxel_size: float, spacing: float) -> torch.Tensor:
    """(nx, ny, nz) float: ray samples that may be skipped from any point whose nearest voxel is this one.

    From the Euclidean distance transform of ~`active` (voxels): every sample skipped lies more than sqrt(3)
    voxels from any active voxel centre, so all 8 voxels of its trilinear lookup are inactive.
    """
    dist = ndimage.distance_transform_edt(~active.numpy())
    return torch.from_numpy(
        np.floor(np.maximum(dist - SKIP_MARGIN_VOXELS, 0.0) * (voxel_size / spacing)).astype(np.float32)
    )


class AlphaGridMarch:
    """What ray marching reads from one alpha grid (nx, ny, nz) on `grid`, built once for any number of cameras.

    A lookup volume holding alpha and a settled flag (+1 where alpha < CERTAIN_FREE, -1 where > CERTAIN_OCCUPIED,
    0 otherwise: its trilinear lookup is +-1 exactly where all 8 neighbours are settled alike), and the samples a
    ray may jump over (`skip_samples`: more than sqrt(3) voxels from any alpha > ALPHA_SKIP, so alpha 0), each one
    copy per thread (`thread_batches`).
    """

    def __init__(self, alpha_grid: torch.Tensor, grid: WorkspaceGrid, spacing: float):
        a_grid = alpha_grid.float()
        settled = (a_grid < CERTAIN_FREE).float() - (a_grid > CERTAIN_OCCUPIED).float()
        self.grid, self.spacing = grid, spacing
        self.volume = thread_batches(torch.stack([a_grid, settled])[None])
        active = a_grid > ALPHA_SKIP
        self.empty = not bool(active.any())
        self.skip = None if self.empty else thread_batches(skip_samples(active, grid.voxel_size, spacing)[None, None])

    def march(
        self, origins: np.ndarray, dirs: np.ndarray, exact_alpha=None, window: int = 4
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Depth by the D rule along rays origins, dirs (R, 3) (world, unit dirs), at the positions where
        `sample_rays` puts the samples in the grid's box.

        Each step of a ray first jumps over samples that may be skipped, then looks up `window` samples, those
        near alpha trilinearly (the others are 0). With `exact_alpha`, a callable points_world (M, 3) -> alpha
        (M,), samples whose 8 trilinear neighbours are not all settled alike take the field's own alpha, so D is
        the D rule on the field wherever the grid could be off. Rays stop once they hit.
        Returns t_hit (R,) (NaN where D never reaches 0.5), hit (R,) bool, t_exit (R,) where rays leave the box.
        """
        grid, spacing, volume, skip = self.grid, self.spacing, self.volume, self.skip
        extent = np.asarray(grid.shape) * grid.voxel_size
        t_near, t_exit, hit_box = grid.ray_intersect(origins, dirs)
        t_exit_out = torch.from_numpy(np.where(hit_box, t_exit, 0.0)).float()
        t_hit = torch.full((len(origins),), float("nan"))
        hit = torch.zeros(len(origins), dtype=torch.bool)
        rays = torch.from_numpy(np.flatnonzero(hit_box))
        if self.empty or len(rays) == 0:
            return t_hit, hit, t_exit_out
        r = rays.numpy()
        # sample k sits at t_near + (k + 0.5) * spacing, as in sample_rays; positions in grid_sample's [-1, 1]
        # coordinates, (z, y, x) order: start + k * step
        scale = 2.0 / extent
        start = (origins[r] + (t_near[r] + 0.5 * spacing)[:, None] * dirs[r] - grid.origin) * scale - 1.0
        step = dirs[r] * spacing * scale
        to_world_scale = torch.from_numpy(1.0 / scale[::-1].copy()).float()
        to_world_origin = torch.from_numpy(grid.origin[::-1].copy()).float()
        # per-ray state, one row per live ray (compacted with one index per step): start (3), step (3), t_near,
        # t_exit, k (index of the next sample), cumulative alpha
        state = torch.from_numpy(
            np.concatenate(
                [start[:, ::-1], step[:, ::-1], t_near[r, None], t_exit[r, None], np.zeros((len(r), 2))], axis=1
            )
        ).float()
        offsets = torch.arange(window, dtype=torch.float32)
        while len(rays):
            start, step, t0, t_end = state[:, 0:3], state[:, 3:6], state[:, 6], state[:, 7]
            k_ray, cum = state[:, 8], state[:, 9]
            k_ray = k_ray + sample_points(skip, torch.addcmul(start, k_ray[:, None], step), mode="nearest")[:, 0]
            k = k_ray[:, None] + offsets[None]  # (R, window)
            t = t0[:, None] + (k + 0.5) * spacing
            valid = t < t_end[:, None]
            pos = torch.addcmul(start[:, None, :], k[..., None], step[:, None, :]).view(-1, 3)
            # samples that may see alpha: those a skip would not jump over; every other one is 0
            near = valid.view(-1) & (sample_points(skip, pos, mode="nearest")[:, 0] == 0)
            near_idx = near.nonzero().squeeze(1)
            near_pos = pos.index_select(0, near_idx)
            look = sample_points(volume, near_pos)
            a_near = look[:, 0].contiguous()
            if exact_alpha is not None:
                ask = (look[:, 1].abs() < 1.0 - 1e-6).nonzero().squeeze(1)  # not all 8 neighbours settled alike
                if len(ask):
                    zyx = (near_pos.index_select(0, ask) + 1.0) * to_world_scale + to_world_origin
                    a_near.index_copy_(0, ask, exact_alpha(zyx.flip(-1)).float())
            a = torch.zeros(t.numel()).index_copy_(0, near_idx, a_near).view(t.shape)
            running = cum[:, None] + torch.cumsum(a, dim=1)
            reached = (running >= DEPTH_THRESHOLD) & valid
            done = reached.any(dim=1)
            d = done.nonzero().squeeze(1)
            first = torch.argmax(reached.index_select(0, d).to(torch.uint8), dim=1)
            ray_d = rays.index_select(0, d)
            t_hit[ray_d] = t.index_select(0, d).gather(1, first[:, None]).squeeze(1)
            hit[ray_d] = True
            keep = (~done & valid[:, -1]).nonzero().squeeze(1)
            state[:, 8] = k_ray + window
            state[:, 9] = running[:, -1]
            state, rays = state.index_select(0, keep), rays.index_select(0, keep)
        return t_hit, hit, t_exit_out


def march_alpha_grid(
    alpha_grid: torch.Tensor,
    grid: WorkspaceGrid,
    origins: np.ndarray,
    dirs: np.ndarray,
    spacing: float,
    exact_alpha=None,
    window: int = 4,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """`AlphaGridMarch(alpha_grid, grid, spacing).march(origins, dirs, exact_alpha, window)` for one camera."""
    return AlphaGridMarch(alpha_grid, grid, spacing).march(origins, dirs, exact_alpha, window)
