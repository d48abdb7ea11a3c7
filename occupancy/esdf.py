"""Euclidean signed distance fields (ESDF) of a thresholded occupancy grid, and the queries planners make on them.

Pure numpy / scipy: it knows nothing of the model or of HTTP. The engine (`OccupancyEngine.esdf`) thresholds its
alpha grid, applies the unknown-voxel policy and hands the boolean grid to `signed_distance`; the policies, the caps
and the voxel sizes a request may ask for are the protocol's (`occupancy_client.protocol`).

The sign and the zero crossing (the convention of every function here, of the docs and of the tests): with voxel
size v and voxel centres c(.) on the grid's lattice,

* a free voxel p:      d(p) = +( min over occupied q of |c(p) - c(q)| - v / 2 )
* an occupied voxel p: d(p) = -( min over free q of |c(p) - c(q)| - v / 2 )

that is the exact Euclidean distance between voxel centres (scipy.ndimage.distance_transform_edt), less half a
voxel, so that a free and an occupied voxel side by side hold +v/2 and -v/2 and the field crosses zero on the face
between them: an occupied voxel is a solid cube. Every |d| is >= v / 2. Along an axis d is the distance to the
nearest occupied cube's face exactly; elsewhere it exceeds the distance to the nearest occupied cube by at most
(sqrt(3) - 1) / 2 v (0.37 v, a corner seen along the diagonal). Values are capped to [-max_distance, max_distance].

The gradient is the direction of increasing distance, a unit vector from edt's feature transform (its
`return_indices`): for a free voxel (c(p) - c(q)) / |c(p) - c(q)| away from its nearest occupied voxel q, for an
occupied voxel (c(q) - c(p)) / |.| towards its nearest free voxel q. At a tie (several nearest voxels) it points
away from one of them, still of unit length. Where the distance is capped, and in a grid with no occupied or no free
voxel, the field is flat and the gradient is 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from occupancy.compiled import compiled, side_by_side
from occupancy.grid import WorkspaceGrid

QUERY_CHUNK = 262_144  # point and sphere queries run in chunks of this many, checking the deadline between


def _no_check(stage: str) -> None:
    pass


def signed_distance(
    occupied: np.ndarray,
    voxel_size: float,
    max_distance: float,
    gradient: bool = True,
    check: Callable[[str], None] = _no_check,
    threads: int = 1,
) -> tuple[np.ndarray, np.ndarray | None]:
    """The ESDF of a boolean grid (the module docstring's convention).

    :param occupied (nx, ny, nz) bool: True where a voxel counts as occupied.
    :param voxel_size: edge length v (m).
    :param max_distance: cap (m), > 0.
    :param gradient: also compute the gradient.
    :param check: called with a stage name before and between the passes (`Deadline.check`).
    :param threads: > 1: the two sides in two threads at once.
    :returns: distance (nx, ny, nz) float32 in [-max_distance, max_distance], and gradient (nx, ny, nz, 3) float32
        (unit or 0) or None.

    Two feature transforms, each over the only region it can matter in: the free side over the occupied voxels'
    bounding box grown by ceil(max_distance / v) voxels (beyond it every free voxel is capped), the occupied side
    over that box grown by one voxel (the nearest free voxel of an occupied one always lies in it).
    """
    occ = np.asarray(occupied, dtype=bool)
    if occ.ndim != 3:
        raise ValueError(f"occupied must be a 3-d grid, got shape {list(occ.shape)}")
    v, cap = float(voxel_size), float(max_distance)
    if not (math.isfinite(v) and v > 0 and math.isfinite(cap) and cap > 0):
        raise ValueError(f"voxel_size and max_distance must be positive, got {v}, {cap}")
    distance = np.full(occ.shape, cap, np.float32)
    grad = np.zeros((*occ.shape, 3), np.float32) if gradient else None
    n_occupied = int(np.count_nonzero(occ))
    if n_occupied == 0:
        return distance, grad
    if n_occupied == occ.size:
        distance.fill(-cap)
        return distance, grad
    lo, hi = [], []
    for axis in range(3):
        present = np.flatnonzero(occ.any(axis=tuple(a for a in range(3) if a != axis)))
        lo.append(int(present[0]))
        hi.append(int(present[-1]) + 1)
    reach = math.ceil(cap / v)
    out_grad = grad if grad is not None else np.zeros((1, 1, 1, 3), np.float32)
    jobs = []
    for sign, grow in ((1.0, reach), (-1.0, 1)):
        region = tuple(slice(max(a - grow, 0), min(b + grow, n)) for a, b, n in zip(lo, hi, occ.shape, strict=True))
        jobs.append((occ, region, sign, v, cap, distance, out_grad, grad is not None))
    check("esdf")
    if threads > 1:  # scipy's feature transform and the numba kernel release the GIL: one side per thread
        side_by_side(_side, jobs)
    else:
        for job in jobs:
            _side(*job)
            check("esdf")
    return distance, grad


def _side(occ, region, sign, v, cap, distance, grad, with_grad) -> None:
    """Fill, in place, the free side (sign +1) or the occupied side (sign -1) of `distance` / `grad` over
    `region` (a tuple of slices of the full grid)."""
    sub = occ[region]
    mine = np.ascontiguousarray(~sub if sign > 0 else sub)  # this side's voxels; edt's zeros are the other side's
    nearest = ndimage.distance_transform_edt(mine, return_distances=False, return_indices=True)
    offset = np.array([s.start for s in region], np.int64)
    _fill_side(nearest, mine, offset, sign, v, cap, distance, grad, with_grad)


@compiled
def _fill_side(
    nearest, mine, offset, sign, v, cap, distance, grad, with_grad
):  # pragma: no cover - compiled; covered through signed_distance
    """distance[offset + p] = sign * min(|nearest[p] - p| v - v / 2, cap) at every voxel p of `mine`, and grad the
    unit direction of increasing distance (-sign (nearest - p) / |.|) where below the cap; float64 arithmetic."""
    half = 0.5 * v
    nx, ny, nz = mine.shape
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if not mine[i, j, k]:
                    continue
                dx = nearest[0, i, j, k] - i
                dy = nearest[1, i, j, k] - j
                dz = nearest[2, i, j, k] - k
                r = math.sqrt(dx * dx + dy * dy + dz * dz)
                d = r * v - half
                a, b, c = i + offset[0], j + offset[1], k + offset[2]
                if d < cap:
                    distance[a, b, c] = sign * d
                    if with_grad:
                        s = -sign / r
                        grad[a, b, c, 0] = dx * s
                        grad[a, b, c, 1] = dy * s
                        grad[a, b, c, 2] = dz * s
                else:
                    distance[a, b, c] = sign * cap


def compile_esdf() -> None:
    """Compile `_fill_side` and `_trilinear` (once per process) on a tiny grid, so that a server's first ESDF does
    not pay for it."""
    occ = np.zeros((4, 4, 4), bool)
    occ[1:3, 1:3, 1:3] = True
    distance, gradient = signed_distance(occ, 0.01, 0.05)
    signed_distance(occ, 0.01, 0.05, gradient=False)
    grid = WorkspaceGrid((0.0, 0.0, 0.0), (0.04, 0.04, 0.04), 0.01)
    trilinear(distance, grid, np.zeros((1, 3)))
    trilinear(gradient, grid, np.zeros((1, 3)))


def trilinear(values: np.ndarray, grid: WorkspaceGrid, points: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of a voxel-centred field at world points.

    :param values (nx, ny, nz) or (nx, ny, nz, C): samples at the voxel centres of `grid`.
    :param points (N, 3): world points (m). Between the box faces and the outermost voxel centres (half a voxel)
        the field is extended as constant (border clamping); points outside the box are the caller's business.
    :returns: (N,) or (N, C) float32; at a voxel centre exactly that voxel's value.
    """
    vals = np.ascontiguousarray(values, dtype=np.float32)
    channels = vals.reshape(*vals.shape[:3], -1)
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.empty((len(pts), channels.shape[3]), np.float32)
    _trilinear(channels, grid.origin.astype(np.float64), float(grid.voxel_size), pts, out)
    return out.reshape(len(pts), *vals.shape[3:])


@compiled
def _trilinear(values, origin, v, points, out):  # pragma: no cover - compiled; covered through trilinear
    """out[p, c] = the trilinear interpolation of values[..., c] at points[p], indices clamped to the grid."""
    nx, ny, nz, nc = values.shape
    for p in range(points.shape[0]):
        ux = min(max((points[p, 0] - origin[0]) / v - 0.5, 0.0), nx - 1.0)
        uy = min(max((points[p, 1] - origin[1]) / v - 0.5, 0.0), ny - 1.0)
        uz = min(max((points[p, 2] - origin[2]) / v - 0.5, 0.0), nz - 1.0)
        i0, j0, k0 = min(int(ux), max(nx - 2, 0)), min(int(uy), max(ny - 2, 0)), min(int(uz), max(nz - 2, 0))
        tx, ty, tz = ux - i0, uy - j0, uz - k0
        i1, j1, k1 = min(i0 + 1, nx - 1), min(j0 + 1, ny - 1), min(k0 + 1, nz - 1)
        for c in range(nc):
            c00 = values[i0, j0, k0, c] * (1.0 - tx) + values[i1, j0, k0, c] * tx
            c10 = values[i0, j1, k0, c] * (1.0 - tx) + values[i1, j1, k0, c] * tx
            c01 = values[i0, j0, k1, c] * (1.0 - tx) + values[i1, j0, k1, c] * tx
            c11 = values[i0, j1, k1, c] * (1.0 - tx) + values[i1, j1, k1, c] * tx
            c0 = c00 * (1.0 - ty) + c10 * ty
            c1 = c01 * (1.0 - ty) + c11 * ty
            out[p, c] = c0 * (1.0 - tz) + c1 * tz


@dataclass
class DistanceField:
    """An ESDF over `grid` (voxel centres at origin + (index + 0.5) * voxel_size, C-order xyz), from the occupancy
    evaluated on `source` (the grid grown by max_distance within the workspace, so that obstacles just outside the
    box count).

    :param distance (nx, ny, nz) float32: signed distance (m), the module docstring's convention.
    :param gradient (nx, ny, nz, 3) float32 or None: unit direction of increasing distance, 0 where capped.
    """

    grid: WorkspaceGrid
    source: WorkspaceGrid
    distance: np.ndarray
    gradient: np.ndarray | None
    threshold: float
    max_distance: float
    unknown_as: str

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: points in the field's box [origin, origin + shape * voxel_size]."""
        p = np.asarray(points, dtype=np.float64)
        return np.all((p >= self.grid.origin) & (p <= self.grid.extent_max), axis=1)

    def at(
        self, points: np.ndarray, check: Callable[[str], None] = _no_check
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distance (N,) float32, gradient (N, 3) float32 and inside (N,) bool at world points (N, 3).

        Inside the box: trilinear interpolation of the distance and of the gradient vectors (so the gradient is
        shorter than 1 between voxel centres whose directions differ). Outside: distance = max_distance, gradient 0,
        inside False (the field knows nothing there; space outside the box counts as free).
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        inside = self.contains(pts)
        distance = np.full(len(pts), self.max_distance, np.float32)
        gradient = np.zeros((len(pts), 3), np.float32)
        for s in range(0, len(pts), QUERY_CHUNK):
            check("esdf")
            sel = np.flatnonzero(inside[s : s + QUERY_CHUNK]) + s
            if len(sel):
                distance[sel] = trilinear(self.distance, self.grid, pts[sel])
                if self.gradient is not None:
                    gradient[sel] = trilinear(self.gradient, self.grid, pts[sel])
        return distance, gradient, inside

    def clearance(
        self, centers: np.ndarray, radii: np.ndarray, check: Callable[[str], None] = _no_check
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed clearance (S,) float32 = distance at the centre (`at`) - radius, colliding (S,) bool = clearance
        < 0, and inside (S,) bool (centre in the box) of spheres. Exact for radii below max_distance: a sphere is
        flagged only where the field is below the cap."""
        distance, _, inside = self.at(centers, check)
        clearance = (distance.astype(np.float64) - np.asarray(radii, dtype=np.float64)).astype(np.float32)
        return clearance, clearance < 0, inside
