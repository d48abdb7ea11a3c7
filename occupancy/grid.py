"""The axis-aligned workspace voxel grid in the world frame (metres).

`origin` is the min corner of voxel [0, 0, 0]; voxel centres lie at origin + (index + 0.5) * voxel_size;
arrays are C-order with axes (x, y, z). This follows nvblox, not cuRobo's centred convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occupancy.compiled import compiled

_SNAP = 1e-6


@compiled
def _slab_test(origins, dirs, lo, hi, t_near, t_far, hit):  # pragma: no cover - compiled; see ray_intersect
    """`WorkspaceGrid.ray_intersect` ray by ray into t_near, t_far, hit (N,)."""
    for r in range(len(origins)):
        near, far = 0.0, np.inf
        usable = True
        for a in range(3):
            o, d = origins[r, a], dirs[r, a]
            if not (np.isfinite(o) and np.isfinite(d)):
                usable = False
            elif d == 0.0:
                # parallel to the slab: inside it for all t or for none (on its plane counts as inside)
                if o < lo[a] or o > hi[a]:
                    far = -np.inf
            else:
                t0, t1 = (lo[a] - o) / d, (hi[a] - o) / d
                near = max(near, min(t0, t1))
                far = min(far, max(t0, t1))
        moving = dirs[r, 0] != 0.0 or dirs[r, 1] != 0.0 or dirs[r, 2] != 0.0
        t_near[r], t_far[r] = near, far
        hit[r] = usable and moving and far > near and np.isfinite(far)


class GridError(ValueError):
    """An invalid grid or sub-box request; `field` names the offending input."""

    def __init__(self, field_name: str, problem: str):
        super().__init__(f"{field_name}: {problem}")
        self.field = field_name
        self.problem = problem


@dataclass(frozen=True)
class WorkspaceGrid:
    """A grid covering [bounds_min, bounds_max] (3,) with cubic voxels of `voxel_size` metres.

    When the box is not a whole number of voxels, the grid extends past bounds_max to the next voxel boundary.
    """

    bounds_min: tuple[float, float, float]
    bounds_max: tuple[float, float, float]
    voxel_size: float

    def __post_init__(self) -> None:
        lo = np.asarray(self.bounds_min, dtype=np.float64)
        hi = np.asarray(self.bounds_max, dtype=np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise GridError("bounds_min", "bounds must be 3 finite numbers each")
        if np.any(hi <= lo):
            raise GridError("bounds_max", f"must exceed bounds_min on every axis, got {lo.tolist()} .. {hi.tolist()}")
        if not (np.isfinite(self.voxel_size) and self.voxel_size > 0):
            raise GridError("voxel_size", f"must be a positive number, got {self.voxel_size}")
        object.__setattr__(self, "bounds_min", tuple(float(v) for v in lo))
        object.__setattr__(self, "bounds_max", tuple(float(v) for v in hi))
        object.__setattr__(self, "voxel_size", float(self.voxel_size))

    @property
    def origin(self) -> np.ndarray:
        return np.asarray(self.bounds_min)

    @property
    def shape(self) -> tuple[int, int, int]:
        extent = (np.asarray(self.bounds_max) - self.origin) / self.voxel_size
        return tuple(int(n) for n in np.maximum(np.ceil(extent - _SNAP), 1))

    @property
    def num_voxels(self) -> int:
        nx, ny, nz = self.shape
        return nx * ny * nz

    @property
    def centre(self) -> np.ndarray:
        """(3,) the centre of the box bounds_min .. bounds_max (m, world)."""
        return (np.asarray(self.bounds_min, dtype=np.float64) + np.asarray(self.bounds_max, dtype=np.float64)) / 2

    @property
    def extent_max(self) -> np.ndarray:
        """Max corner (3,) of the last voxel (>= bounds_max)."""
        return self.origin + np.asarray(self.shape) * self.voxel_size

    def axis_centers(self) -> list[np.ndarray]:
        """The voxel centres' coordinates along x, y and z: arrays (nx,), (ny,), (nz,) in metres."""
        return [self.origin[a] + (np.arange(n) + 0.5) * self.voxel_size for a, n in enumerate(self.shape)]

    def centers(self) -> np.ndarray:
        """All voxel centres (nx * ny * nz, 3), C-order over (x, y, z)."""
        gx, gy, gz = np.meshgrid(*self.axis_centers(), indexing="ij")
        return np.stack([gx.reshape(-1), gy.reshape(-1), gz.reshape(-1)], axis=1)

    def index_to_world(self, index: np.ndarray) -> np.ndarray:
        """Integer (or fractional) indices (N, 3) -> voxel centres (N, 3) in metres."""
        return self.origin + (np.asarray(index, dtype=np.float64) + 0.5) * self.voxel_size

    def world_to_index(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> containing voxel indices (N, 3) int64 and an inside mask (N,)."""
        idx = np.floor((np.asarray(points_world, dtype=np.float64) - self.origin) / self.voxel_size).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=1)
        return idx, inside

    def contains(self, points_world: np.ndarray) -> np.ndarray:
        """(N,) bool: points inside [bounds_min, bounds_max]."""
        p = np.asarray(points_world, dtype=np.float64)
        return np.all((p >= np.asarray(self.bounds_min)) & (p <= np.asarray(self.bounds_max)), axis=1)

    def sub_grid(self, bounds_min=None, bounds_max=None, voxel_size: float | None = None) -> WorkspaceGrid:
        """A grid over a sub-box of this workspace at any resolution (defaults: the whole box, this voxel size).

        Raises GridError when the sub-box is inverted or leaves the workspace (tolerance 1e-6 m).
        """
        lo = np.asarray(self.bounds_min if bounds_min is None else bounds_min, dtype=np.float64)
        hi = np.asarray(self.bounds_max if bounds_max is None else bounds_max, dtype=np.float64)
        size = self.voxel_size if voxel_size is None else voxel_size
        for name, v in (("bounds_min", lo), ("bounds_max", hi)):
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise GridError(name, "must be 3 finite numbers")
            if np.any(v < np.asarray(self.bounds_min) - _SNAP) or np.any(v > np.asarray(self.bounds_max) + _SNAP):
                raise GridError(
                    name,
                    f"{v.tolist()} lies outside the workspace {list(self.bounds_min)} .. {list(self.bounds_max)}",
                )
        # bounds within the tolerance outside lie on the face: the grid must not gain a layer outside the workspace
        lo, hi = np.maximum(lo, self.bounds_min), np.minimum(hi, self.bounds_max)
        if np.any(hi <= lo):
            raise GridError("bounds_max", f"must exceed bounds_min on every axis, got {lo.tolist()} .. {hi.tolist()}")
        return WorkspaceGrid(tuple(lo), tuple(hi), size)

    def ray_intersect(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Slab test of rays against [bounds_min, bounds_max].

        origins, dirs: (N, 3). Returns t_near (N,), t_far (N,) along the ray (t_near >= 0) and hit (N,) bool.
        A ray with a non-finite origin or a zero or non-finite direction never hits, so every hit has a finite
        t_far and a march along it ends.
        """
        origins = np.ascontiguousarray(origins, dtype=np.float64).reshape(-1, 3)
        dirs = np.ascontiguousarray(dirs, dtype=np.float64).reshape(-1, 3)
        if len(origins) != len(dirs):
            raise ValueError(f"{len(origins)} origins and {len(dirs)} directions")
        t_near, t_far = np.empty(len(origins)), np.empty(len(origins))
        hit = np.empty(len(origins), dtype=np.bool_)
        _slab_test(
            origins,
            dirs,
            np.asarray(self.bounds_min, np.float64),
            np.asarray(self.bounds_max, np.float64),
            t_near,
            t_far,
            hit,
        )
        return t_near, t_far, hit

    def to_dict(self) -> dict:
        return {
            "origin": self.origin.tolist(),
            "voxel_size": self.voxel_size,
            "shape": list(self.shape),
            "axis_order": "xyz",
        }
