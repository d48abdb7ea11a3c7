"""Occupied voxels in the formats other robotics software reads: a ROS `sensor_msgs/PointCloud2` buffer and an
OctoMap binary tree (`.bt`, written by the OctoMap library itself through its Python binding `pyoctomap`).

It knows nothing of the model or of HTTP; the engine hands it its grids.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from occupancy.grid import WorkspaceGrid
from occupancy_client.protocol import STATE_FREE, STATE_OCCUPIED

POINTFIELD_FLOAT32 = 7  # sensor_msgs/PointField.FLOAT32
POINTCLOUD2_FIELDS = tuple(
    {"name": name, "offset": 4 * i, "datatype": POINTFIELD_FLOAT32, "count": 1}
    for i, name in enumerate(("x", "y", "z", "alpha"))
)
POINTCLOUD2_DTYPE = np.dtype({"names": ["x", "y", "z", "alpha"], "formats": ["<f4"] * 4, "offsets": [0, 4, 8, 12]})
POINT_STEP = POINTCLOUD2_DTYPE.itemsize  # 16 bytes

OCTOMAP_KEY_HALF = 2**15  # OctoMap's 16-level keys: cells -32768 .. 32767 voxels from the origin on each axis
OCTOMAP_CHUNK = 65_536  # voxels inserted per call, checking the deadline between


def _no_check(stage: str) -> None:
    pass


@dataclass
class PointCloud2:
    """The fields of a `sensor_msgs/PointCloud2` (header aside): one row of `width` points, little endian, each
    point x, y, z (m, world frame) and alpha, float32 at offsets 0, 4, 8, 12 (point_step 16)."""

    width: int
    data: bytes
    height: int = 1
    fields: list[dict] = field(default_factory=lambda: [dict(f) for f in POINTCLOUD2_FIELDS])
    is_bigendian: bool = False
    point_step: int = POINT_STEP
    is_dense: bool = True  # no NaN point

    @property
    def row_step(self) -> int:
        return self.point_step * self.width

    def header(self) -> dict:
        """Every field but `data`, as the API echoes them."""
        return {
            "height": self.height,
            "width": self.width,
            "fields": [dict(f) for f in self.fields],
            "is_bigendian": self.is_bigendian,
            "point_step": self.point_step,
            "row_step": self.row_step,
            "is_dense": self.is_dense,
        }


def pointcloud2(points: np.ndarray, alpha: np.ndarray) -> PointCloud2:
    """Points (N, 3) (m) and their alpha (N,) -> a PointCloud2 buffer (N x 16 bytes, little endian float32)."""
    pts = np.asarray(points)
    buf = np.empty(len(pts), POINTCLOUD2_DTYPE)
    for i, name in enumerate(("x", "y", "z")):
        buf[name] = pts[:, i]
    buf["alpha"] = np.asarray(alpha).reshape(-1)
    return PointCloud2(width=len(pts), data=buf.tobytes())


def octomap_available() -> bool:
    """True when the OctoMap binding (`pyoctomap`, the service extra) can be imported."""
    return importlib.util.find_spec("pyoctomap") is not None


def octomap_grid_problem(grid: WorkspaceGrid) -> tuple[str, str] | None:
    """(field, problem) when `grid` cannot be written as an OctoMap tree at its voxel size, else None: OctoMap's
    cells have their faces at integer multiples of the resolution, so the grid's origin must lie on that lattice,
    and its keys reach 32,768 cells from the origin."""
    v = grid.voxel_size
    steps = grid.origin / v
    if np.any(np.abs(steps - np.round(steps)) > 1e-6):
        return (
            "bounds_min",
            f"{grid.origin.tolist()} is not a whole number of voxels ({v:g} m) from the origin; OctoMap's cells "
            "start at integer multiples of the voxel size, so pick bounds_min on that lattice",
        )
    if np.any(np.round(steps) < -OCTOMAP_KEY_HALF) or np.any(np.round(steps) + grid.shape > OCTOMAP_KEY_HALF):
        return "voxel_size", f"OctoMap reaches {OCTOMAP_KEY_HALF} voxels from the origin; {v:g} m is too fine here"
    return None


def octomap_bt(state: np.ndarray, grid: WorkspaceGrid, check: Callable[[str], None] = _no_check) -> bytes:
    """An OctoMap binary tree (`.bt` bytes) of a state grid (nx, ny, nz) uint8 on `grid`: an occupied leaf per
    occupied voxel (1), a free leaf per free voxel (0), unknown voxels (255) left out, as octomap_server writes
    them; resolution = the voxel size, leaves pruned by the library where eight siblings agree.

    :param check: called between chunks of OCTOMAP_CHUNK voxels (`Deadline.check`).
    """
    import pyoctomap

    problem = octomap_grid_problem(grid)
    if problem:
        raise ValueError(f"{problem[0]}: {problem[1]}")
    tree = pyoctomap.OcTree(grid.voxel_size)
    flat = np.asarray(state).reshape(-1)
    for label, occupied in ((STATE_OCCUPIED, True), (STATE_FREE, False)):
        index = np.flatnonzero(flat == label)
        for s in range(0, len(index), OCTOMAP_CHUNK):
            check("voxels")
            ijk = np.stack(np.unravel_index(index[s : s + OCTOMAP_CHUNK], grid.shape), axis=1)
            tree.updateNodes(grid.index_to_world(ijk).tolist(), occupied, True)  # lazy: inner nodes once, below
    check("voxels")
    tree.updateInnerOccupancy()
    data = tree.writeBinary()  # the library converts to maximum likelihood and prunes before writing
    if not isinstance(data, bytes):
        raise RuntimeError("OctoMap failed to write the tree")
    return data
