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

from occupancy.compiled import compiled, run_in_parts, side_by_side
from occupancy.grid import WorkspaceGrid

DEPTH_THRESHOLD = 0.5


@dataclass
class RaySamples:
    """t: (R, S) distances along unit rays (m); valid: (R, S) inside the box; points: (R, S, 3) world."""

    t: torch.Tensor
    valid: torch.Tensor
    points: torch.Tensor
    t_exit: torch.Tensor

    def to(self, device: torch.device) -> RaySamples:
        return RaySamples(self.t.to(device), self.valid.to(device), self.points.to(device), self.t_exit.to(device))


def max_samples_per_ray(grid: WorkspaceGrid, spacing: float) -> int:
    """The most samples at `spacing` that a straight ray can have inside `grid`'s box (its diagonal), plus one:
    the bound of every loop along a ray, whatever the camera."""
    diagonal = float(np.linalg.norm(np.asarray(grid.bounds_max) - np.asarray(grid.bounds_min)))
    return int(np.ceil(diagonal / spacing)) + 1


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
    num = min(max(int(np.ceil(span.max(initial=0.0) / spacing)), 1), max_samples_per_ray(grid, spacing))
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


def composite_weights(alpha: torch.Tensor) -> torch.Tensor:
    """alpha (R, S) -> each sample's weight in its pixel (R, S): its alpha times the transmittance before it."""
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha[:, :-1] + 1e-10], dim=1), dim=1)
    return alpha * trans


def composite(alpha: torch.Tensor, rgb: torch.Tensor, background: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """alpha (R, S), rgb (R, S, 3), background (R, 3) -> pixel colour (R, 3) and accumulated opacity (R,)."""
    weights = composite_weights(alpha)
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


def render_rays(
    net,
    volume: torch.Tensor,
    samples: RaySamples,
    dirs: np.ndarray | torch.Tensor,
    background: torch.Tensor,
    views=None,
) -> dict:
    """Run the renderer MLP (`net.radiance`, given the source `views` where it reads their colours) at the valid
    samples of `samples` and composite. dirs: (R, 3) unit ray directions, world.

    Returns rgb (R, 3), opacity (R,), alpha and sigma (R, S) (0 at invalid samples), on the samples' device.
    """
    device = samples.points.device
    flat_valid = samples.valid.reshape(-1)
    pts = samples.points.reshape(-1, 3)[flat_valid]
    d = torch.as_tensor(dirs, dtype=torch.float32, device=device)[:, None, :].expand_as(samples.points)
    d = d.reshape(-1, 3)[flat_valid]
    sigma, rgb = net.radiance(volume, pts, d, views)
    R, S = samples.valid.shape
    sigma = torch.zeros(R * S, dtype=torch.float32, device=device).masked_scatter(flat_valid, sigma).view(R, S)
    color = torch.zeros(R * S, 3, dtype=torch.float32, device=device)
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
    hi = lo = F.pad(coarse_alpha.float()[None, None], (1, 1, 1, 1, 1, 1), mode="replicate")[0, 0]
    for axis in range(3):  # max and min over each 2x2x2 block of neighbours
        n = hi.shape[axis] - 1
        hi = torch.maximum(hi.narrow(axis, 0, n), hi.narrow(axis, 1, n))
        lo = torch.minimum(lo.narrow(axis, 0, n), lo.narrow(axis, 1, n))
    block = (hi < CERTAIN_FREE) | (lo > CERTAIN_OCCUPIED)  # block b holds coarse voxels b - 1 and b
    # fine voxel i reads block (i + 1) // 2: entry i + 1 of the block repeated twice
    for axis, n in enumerate(fine_shape):
        block = block.repeat_interleave(2, dim=axis).narrow(axis, 1, n)
    return block.contiguous()


SKIP_MARGIN_VOXELS = 1.5  # per axis: a sample's nearest voxel is within 0.5, its trilinear lookup within 1 more


@compiled
def _chessboard_pass(dist, strides, axis, first, last):  # pragma: no cover - compiled; covered through skip_samples
    """One separable step of the chessboard distance transform (Meijster et al. 2000, the L-infinity case):
    each row of `dist` (nx, ny, nz) int32 along `axis` becomes, at i, the min over the row's j of
    max(|i - j|, dist[j]), in linear time, in place (`dist` C-contiguous). Rows whose index along the next axis
    lies in [first, last); strides: the array's element strides."""
    shape = dist.shape
    flat = dist.reshape(-1)
    n = shape[axis]
    a1, a2 = (axis + 1) % 3, (axis + 2) % 3
    g = np.empty(n, np.int32)
    s = np.empty(n, np.int64)  # the envelope's rows, and from where each one is the minimum
    t = np.empty(n, np.int64)
    for i1 in range(first, last):
        for i2 in range(shape[a2]):
            base = i1 * strides[a1] + i2 * strides[a2]
            for i in range(n):
                g[i] = flat[base + i * strides[axis]]
            q = 0
            s[0] = 0
            t[0] = 0
            for u in range(1, n):
                while q >= 0 and max(abs(t[q] - s[q]), g[s[q]]) > max(abs(t[q] - u), g[u]):
                    q -= 1
                if q < 0:
                    q = 0
                    s[0] = u
                else:
                    i = s[q]
                    if g[i] <= g[u]:
                        w = 1 + max(i + g[u], (i + u) // 2)
                    else:
                        w = 1 + min(u - g[i], (i + u) // 2)
                    if w < n:
                        q += 1
                        s[q] = u
                        t[q] = w
            for u in range(n - 1, -1, -1):
                flat[base + u * strides[axis]] = max(abs(u - s[q]), g[s[q]])
                if u == t[q]:
                    q -= 1


def chessboard_distance(active: np.ndarray) -> np.ndarray:
    """(nx, ny, nz) int32: the chessboard (L-infinity) distance in voxels from each voxel to the nearest True of
    `active` (nx, ny, nz) bool, which must hold one; the values of scipy's distance_transform_cdt(~active,
    "chessboard") in three separable passes, each on torch's thread count, faster than scipy's on the workspace
    grid (docs/engine.md)."""
    if not active.any():
        raise ValueError("chessboard_distance needs at least one True voxel")
    dist = np.where(active, 0, sum(active.shape) + 1).astype(np.int32)
    strides = tuple(s // dist.itemsize for s in dist.strides)
    for axis in (2, 1, 0):
        rows = dist.shape[(axis + 1) % 3]
        bounds = np.linspace(0, rows, max(min(torch.get_num_threads(), rows), 1) + 1).astype(int)
        side_by_side(
            _chessboard_pass, [(dist, strides, axis, a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        )
    return dist


def skip_samples(active: torch.Tensor, voxel_size: float, spacing: float) -> torch.Tensor:
    """(nx, ny, nz) float: ray samples that may be skipped from any point whose nearest voxel is this one.

    From the chessboard distance of ~`active` (voxels) to `active`, a lower bound of the Euclidean one: the
    samples a jump passes over lie less than (distance - 1) voxels from the nearest voxel along every axis, so the
    8 voxels of each one's trilinear lookup lie nearer than `distance` and are inactive.
    """
    dist = torch.from_numpy(chessboard_distance(active.numpy())).float()
    return torch.floor((dist - SKIP_MARGIN_VOXELS).clamp_(min=0.0) * (voxel_size / spacing))


MARCH_GRID, MARCH_COLLECT, MARCH_EXACT = 0, 1, 2
EXACT_PER_ROUND = 16  # at most this many unsettled samples per ray and round
# unsettled samples collected past where the grid's own alpha crosses: none in the first round; one more in later
# rounds, for rays still live (they read less alpha than the grid promised, or filled a round): 5 rounds against 9
# on the bench's request
EXACT_PAST_ESTIMATE_FIRST, EXACT_PAST_ESTIMATE_LATER = 0, 1
# later rounds collect up to about this many samples in all past the estimate, shared among the live rays (at least
# EXACT_PAST_ESTIMATE_LATER each): a few live rays end in one round instead of a tail of tiny ones, each of which
# costs about 0.7 ms (the bench's depth map 0.86x the time in turn, the same depths)
EXACT_ROUND_POINTS = 2048


@compiled
def _march_rays(
    rays, u0, du, t0, t_exit, k_end, spacing, alpha, skip, min_exact, mode, past_estimate, k_state, cum_state,
    counts, collected, t_hit
):  # pragma: no cover - compiled; covered through AlphaGridMarch  # fmt: skip
    """March each ray r of `rays` from sample k_state[r] with cumulative alpha cum_state[r]. Sample k lies at
    t0[r] + k * spacing (valid below t_exit[r] and k < k_end[r], the bound of the loop) and at index-space
    position u0[r] + k * du[r] (voxel i's centre at i), with trilinear alpha from `alpha` (nx, ny, nz) float32
    (border clamp); a sample jumps `skip` (nx, ny, nz) samples ahead from its nearest voxel. t_hit[r] gets the t
    of the D-rule hit.

    A sample is settled when its 8 trilinear neighbours are all below CERTAIN_FREE or all above
    CERTAIN_OCCUPIED, or its trilinear alpha is below `min_exact`; only unsettled samples need the exact
    field. Per mode:
      MARCH_GRID: every sample takes the grid's alpha;
      MARCH_COLLECT: settled samples take the grid's alpha; collected[r, j] = k of the j-th unsettled sample,
        up to EXACT_PER_ROUND of them, `past_estimate` past where the grid's alpha alone crosses the threshold,
        or as far as settled samples alone reach it; counts[r] = how many. With some, k_state and cum_state move
        to the first of them; without, the ray ends here (hit or not);
      MARCH_EXACT: from there, unsettled samples take collected[r, j] (now their exact alpha) in order; past the
        last of them, at the next unsettled sample, k_state and cum_state are saved and counts[r] = -1 (live).
    A ray that leaves the box without a hit keeps t_hit NaN.
    """
    nx, ny, nz = alpha.shape
    for r in rays:
        k = k_state[r]
        cum = cum_state[r]
        est = cum
        j = 0
        past = 0
        live = False
        while True:
            t = t0[r] + k * spacing
            if k >= k_end[r] or t >= t_exit[r]:
                break
            ux = min(max(u0[r, 0] + k * du[r, 0], 0.0), nx - 1.0)
            uy = min(max(u0[r, 1] + k * du[r, 1], 0.0), ny - 1.0)
            uz = min(max(u0[r, 2] + k * du[r, 2], 0.0), nz - 1.0)
            jump = skip[int(np.rint(ux)), int(np.rint(uy)), int(np.rint(uz))]
            if jump > 0:
                k += int(jump)
                continue
            x0, y0, z0 = int(ux), int(uy), int(uz)
            fx, fy, fz = ux - x0, uy - y0, uz - z0
            x1, y1, z1 = min(x0 + 1, nx - 1), min(y0 + 1, ny - 1), min(z0 + 1, nz - 1)
            c000, c001 = alpha[x0, y0, z0], alpha[x0, y0, z1]
            c010, c011 = alpha[x0, y1, z0], alpha[x0, y1, z1]
            c100, c101 = alpha[x1, y0, z0], alpha[x1, y0, z1]
            c110, c111 = alpha[x1, y1, z0], alpha[x1, y1, z1]
            a = (1 - fx) * ((1 - fy) * ((1 - fz) * c000 + fz * c001) + fy * ((1 - fz) * c010 + fz * c011)) + fx * (
                (1 - fy) * ((1 - fz) * c100 + fz * c101) + fy * ((1 - fz) * c110 + fz * c111)
            )
            if mode != MARCH_GRID:
                hi = max(max(max(c000, c001), max(c010, c011)), max(max(c100, c101), max(c110, c111)))
                lo = min(min(min(c000, c001), min(c010, c011)), min(min(c100, c101), min(c110, c111)))
                if not (hi < CERTAIN_FREE or lo > CERTAIN_OCCUPIED or a < min_exact):
                    if mode == MARCH_EXACT:
                        if j == counts[r]:
                            live = True
                            break
                        a = collected[r, j]
                        j += 1
                    else:
                        if j == 0:
                            k_state[r] = k
                            cum_state[r] = cum
                        collected[r, j] = k
                        j += 1
                        est += a
                        past += est >= DEPTH_THRESHOLD
                        if j == EXACT_PER_ROUND or past > past_estimate:
                            break
                        k += 1
                        continue
                else:
                    est += a
            cum += a
            if cum >= DEPTH_THRESHOLD:
                if mode != MARCH_COLLECT or j == 0:
                    t_hit[r] = t
                break
            k += 1
        if mode == MARCH_COLLECT:
            counts[r] = j
        elif mode == MARCH_EXACT and live:
            k_state[r] = k
            cum_state[r] = cum
            counts[r] = -1


@compiled
def _collected_points(rays, counts, collected, t0, origins, dirs, spacing, points):  # pragma: no cover - compiled
    """points (sum of counts[rays], 3) float32 <- the world positions of the samples collected[r, :counts[r]] of
    each ray r of `rays` in order (sample k at t0[r] + k * spacing along origins[r], dirs[r], in float64)."""
    m = 0
    for r in rays:
        for j in range(counts[r]):
            t = t0[r] + collected[r, j] * spacing
            for axis in range(3):
                points[m, axis] = origins[r, axis] + t * dirs[r, axis]
            m += 1


@compiled
def _scatter_collected(rays, counts, alpha, collected):  # pragma: no cover - compiled
    """collected[r, :counts[r]] <- alpha, the values of `_collected_points`' points in its order."""
    m = 0
    for r in rays:
        for j in range(counts[r]):
            collected[r, j] = alpha[m]
            m += 1


class AlphaGridMarch:
    """What ray marching reads from one alpha grid (nx, ny, nz) on `grid`, built once for any number of cameras:
    the grid as float32 and the samples a ray may jump over (`skip_samples`: more than a voxel per axis from any
    alpha > ALPHA_SKIP, so alpha 0). Rays run through a compiled loop (`_march_rays`), one ray at a time, in
    interleaved parts on torch's thread count (the loop releases the GIL).
    """

    def __init__(self, alpha_grid: torch.Tensor, grid: WorkspaceGrid, spacing: float):
        self.grid, self.spacing = grid, spacing
        self.alpha = np.ascontiguousarray(alpha_grid.float().numpy())
        active = alpha_grid > ALPHA_SKIP
        self.empty = not bool(active.any())
        self.skip = None if self.empty else skip_samples(active, grid.voxel_size, spacing).numpy()

    def _run(self, rays: np.ndarray, *args) -> None:
        run_in_parts(_march_rays, rays, *args, interleaved=True)

    def may_hold_alpha(self, points_world: np.ndarray) -> np.ndarray:
        """(...,) bool at world points (..., 3): False where the march takes alpha 0 without looking (the nearest
        voxel's jump is over 0 samples: more than a voxel per axis from any alpha > ALPHA_SKIP), as `_march_rays`
        reads the jump field."""
        if self.empty:
            return np.zeros(points_world.shape[:-1], bool)
        lo = np.asarray(self.grid.bounds_min, np.float64)
        shape = np.asarray(self.alpha.shape)
        u = np.clip((np.asarray(points_world, np.float64) - lo) / self.grid.voxel_size - 0.5, 0.0, shape - 1.0)
        i = np.rint(u).astype(np.int64)
        return self.skip[i[..., 0], i[..., 1], i[..., 2]] == 0

    def march(
        self, origins: np.ndarray, dirs: np.ndarray, exact_alpha=None, min_exact_alpha: float = 0.0
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Depth by the D rule along rays origins, dirs (R, 3) (world, unit dirs), at the positions where
        `sample_rays` puts the samples in the grid's box, with trilinear lookups of the grid.

        With `exact_alpha`, a callable points_world (M, 3) float32 -> alpha (M,), samples whose 8 trilinear
        neighbours are not all settled alike take the field's own alpha, so D is the D rule on the field wherever
        the grid could be off; with `min_exact_alpha` > 0, those whose trilinear alpha is below it keep the grid's
        (a tolerance: fewer field evaluations where a sample adds little to the cumulative alpha). The field runs
        in rounds, each on the unsettled samples of every live ray up to where the grid's alpha would hit (and
        EXACT_PAST_ESTIMATE_FIRST samples past it; in later rounds EXACT_PAST_ESTIMATE_LATER, or more where few rays
        are live: EXACT_ROUND_POINTS shared among them); rays the exact alpha does not stop go on next round.
        Returns t_hit (R,) (NaN where D never reaches 0.5), hit (R,) bool, t_exit (R,) where rays leave the box.
        """
        origins = np.asarray(origins, np.float64)
        dirs = np.asarray(dirs, np.float64)
        t_near, t_exit, hit_box = self.grid.ray_intersect(origins, dirs)
        t_exit_out = torch.from_numpy(np.where(hit_box, t_exit, 0.0)).float()
        t_hit = np.full(len(origins), np.nan)
        rays = np.flatnonzero(hit_box)
        if self.empty or len(rays) == 0:
            return torch.from_numpy(t_hit).float(), torch.zeros(len(origins), dtype=torch.bool), t_exit_out
        g = self.grid
        t0 = t_near + 0.5 * self.spacing  # sample k at t0 + k * spacing, as in sample_rays
        u0 = (origins + t0[:, None] * dirs - g.origin) / g.voxel_size - 0.5
        du = dirs * (self.spacing / g.voxel_size)
        k_state = np.zeros(len(origins), np.int64)
        cum_state = np.zeros(len(origins))
        counts = np.zeros(len(origins), np.int64)
        # every ray's loop ends: at most the box diagonal in samples, whatever t0 and t_exit hold
        k_end = np.minimum(
            np.ceil(np.where(hit_box, t_exit - t0, 0.0) / self.spacing), max_samples_per_ray(g, self.spacing)
        ).astype(np.int64)
        fixed = (u0, du, t0, t_exit, k_end, float(self.spacing), self.alpha, self.skip, float(min_exact_alpha))
        if exact_alpha is None:
            self._run(rays, *fixed, MARCH_GRID, 0, k_state, cum_state, counts, np.zeros((1, 1)), t_hit)
            return torch.from_numpy(t_hit).float(), torch.from_numpy(np.isfinite(t_hit)), t_exit_out
        collected = np.zeros((len(origins), EXACT_PER_ROUND))
        past_estimate = EXACT_PAST_ESTIMATE_FIRST
        while len(rays):  # rays not yet ended
            self._run(rays, *fixed, MARCH_COLLECT, past_estimate, k_state, cum_state, counts, collected, t_hit)
            rays = rays[counts[rays] > 0]  # the others ended without needing the field
            if not len(rays):
                break
            points = np.empty((int(counts[rays].sum()), 3), np.float32)
            _collected_points(rays, counts, collected, t0, origins, dirs, float(self.spacing), points)
            alpha = exact_alpha(torch.from_numpy(points)).float().numpy()
            _scatter_collected(rays, counts, alpha, collected)
            self._run(rays, *fixed, MARCH_EXACT, 0, k_state, cum_state, counts, collected, t_hit)
            rays = rays[counts[rays] == -1]
            shared = EXACT_ROUND_POINTS // max(len(rays), 1)
            past_estimate = min(max(shared, EXACT_PAST_ESTIMATE_LATER), EXACT_PER_ROUND)
        return torch.from_numpy(t_hit).float(), torch.from_numpy(np.isfinite(t_hit)), t_exit_out


def lattice_lines(n: int) -> np.ndarray:
    """(n,) bool: the rows (or columns) of an image n pixels high (or wide) on `image_lattice`: every other one from
    the first, and the last; each other one lies between two of them."""
    on = np.zeros(n, bool)
    on[::2] = True
    on[-1:] = True
    return on


def image_lattice(height: int, width: int) -> np.ndarray:
    """(H, W) bool: the pixels a depth map is marched at first, on `lattice_lines` both ways; every other pixel lies
    between two of them along its row or column, or four diagonally (`fill_off_lattice`)."""
    return lattice_lines(height)[:, None] & lattice_lines(width)[None, :]


@compiled
def _fill_off_lattice(z, rows_on, cols_on, tolerance, undecided):  # pragma: no cover - compiled; via fill_off_lattice
    """`fill_off_lattice` on z (H, W) float64 and undecided (H, W) bool, in place; rows_on (H,) and cols_on (W,)
    bool: `lattice_lines`."""
    height, width = z.shape
    for v in range(height):
        row_on = rows_on[v]
        v0, v1 = (v, v) if row_on else (v - 1, v + 1)
        for u in range(width):
            col_on = cols_on[u]
            if row_on and col_on:
                continue
            u0, u1 = (u, u) if col_on else (u - 1, u + 1)
            hits = 0
            lo, hi, inverse = np.inf, -np.inf, 0.0
            for corner in range(4):
                zc = z[v0 if corner < 2 else v1, u0 if corner % 2 == 0 else u1]
                if zc == zc:  # a hit (not NaN)
                    hits += 1
                    lo, hi = min(lo, zc), max(hi, zc)
                    inverse += 1.0 / zc
            if hits == 4 and hi - lo <= tolerance:
                z[v, u] = 4.0 / inverse
            elif hits > 0:
                undecided[v, u] = True


def fill_off_lattice(z: np.ndarray, tolerance: float) -> np.ndarray:
    """Complete a z-depth map z (H, W) float64 (m; NaN: no hit), known at `image_lattice`'s pixels and NaN at the
    others, in place, from the lattice pixels each other pixel lies between: where all of them hit within
    `tolerance` (m) of each other (one surface), the mean of their inverse depths, inverted (exact on a plane);
    where none hits, no hit. Returns (H, W) bool: the pixels neither rule decides (an edge, or a hit beside a
    miss), which need a march of their own."""
    undecided = np.zeros(z.shape, bool)
    _fill_off_lattice(z, lattice_lines(z.shape[0]), lattice_lines(z.shape[1]), float(tolerance), undecided)
    return undecided


# rays per march call: bounds a pass's arrays (about 300 B a ray) and its time between checks
MARCH_CHUNK_RAYS = 1 << 18


def lattice_depth_maps(cameras, on_lattice, march_rays, tolerance: float, check=None) -> list[np.ndarray]:
    """z-depth maps (H, W) float64 (m; NaN: no hit) of `cameras` (`Camera`s), whose rays march_rays(origins (N, 3),
    dirs (N, 3), world) -> t_hit (N,) (m along the unit rays; NaN: no hit) marches: first at `image_lattice`'s
    pixels of the cameras with on_lattice[i] and at every pixel of the others, then at the pixels
    `fill_off_lattice` leaves undecided (`tolerance`, m). Each pass marches the cameras' rays together, in calls of
    at most MARCH_CHUNK_RAYS rays; `check()`, where given, runs before each camera's share of a call is built (a
    lens model's inversion costs about 1 s per megapixel) and before each march (a deadline)."""
    maps = [np.full((camera.height, camera.width), np.nan) for camera in cameras]

    def rays_at(camera, flat: np.ndarray):  # the rays of the pixels at flat indices, row-major
        uv = np.empty((len(flat), 2))
        uv[:, 0], uv[:, 1] = flat % camera.width, flat // camera.width
        return camera.rays(uv)

    def march_batch(batch: list[tuple[int, np.ndarray]]) -> None:
        if len(batch) == 1:  # one camera's rays go to the march as they come
            if check is not None:
                check()
            origins, dirs, z_scale = rays_at(cameras[batch[0][0]], batch[0][1])
        else:
            n = sum(len(flat) for _, flat in batch)
            origins, dirs, z_scale, start = np.empty((n, 3)), np.empty((n, 3)), np.empty(n), 0
            for i, flat in batch:
                if check is not None:
                    check()
                end = start + len(flat)
                origins[start:end], dirs[start:end], z_scale[start:end] = rays_at(cameras[i], flat)
                start = end
        if check is not None:
            check()
        t_hit = np.asarray(march_rays(origins, dirs))
        del origins, dirs
        start = 0
        for i, flat in batch:
            end = start + len(flat)
            maps[i].reshape(-1)[flat] = t_hit[start:end] * z_scale[start:end]
            start = end

    def march(pixels: list[np.ndarray]) -> None:  # flat pixel indices per camera
        batch, size = [], 0
        for i, flat in enumerate(pixels):
            for first in range(0, len(flat), MARCH_CHUNK_RAYS):
                piece = flat[first : first + MARCH_CHUNK_RAYS]
                if batch and size + len(piece) > MARCH_CHUNK_RAYS:
                    march_batch(batch)
                    batch, size = [], 0
                batch.append((i, piece))
                size += len(piece)
        if batch:
            march_batch(batch)

    march(
        [
            np.flatnonzero(image_lattice(camera.height, camera.width))
            if on
            else np.arange(camera.width * camera.height)
            for camera, on in zip(cameras, on_lattice, strict=True)
        ]
    )
    march(
        [
            np.flatnonzero(fill_off_lattice(z, tolerance)) if on else np.zeros(0, np.int64)
            for z, on in zip(maps, on_lattice, strict=True)
        ]
    )
    return maps


def compile_march() -> None:
    """Compile `_march_rays`, the slab test and `_fill_off_lattice` (about 2 s, once per process) by marching one
    ray through a tiny grid, so that a server's first request does not pay for it."""
    grid = WorkspaceGrid((0.0, 0.0, 0.0), (0.04, 0.04, 0.04), 0.01)
    alpha = torch.zeros(grid.shape)
    alpha[2:, :, :] = 0.5
    march = AlphaGridMarch(alpha, grid, 0.005)
    origins, dirs = np.array([[-0.1, 0.02, 0.02]]), np.array([[1.0, 0.0, 0.0]])
    march.march(origins, dirs)
    march.march(origins, dirs, lambda points: torch.full((len(points),), 0.5))
    fill_off_lattice(np.full((3, 3), np.nan), 0.01)


def march_alpha_grid(
    alpha_grid: torch.Tensor,
    grid: WorkspaceGrid,
    origins: np.ndarray,
    dirs: np.ndarray,
    spacing: float,
    exact_alpha=None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """`AlphaGridMarch(alpha_grid, grid, spacing).march(origins, dirs, exact_alpha)` for one camera."""
    return AlphaGridMarch(alpha_grid, grid, spacing).march(origins, dirs, exact_alpha)
