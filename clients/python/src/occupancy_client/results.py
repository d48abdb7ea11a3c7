"""Typed results, decoded from either response variant (JSON with base64 arrays, or one .npz with a "meta" entry).

Grid conventions (the project's): `origin` is the min corner of voxel [0, 0, 0], voxel centres lie at
``origin + (index + 0.5) * voxel_size``, arrays are C-order over (x, y, z) in the world frame, metres.
"""

from __future__ import annotations

import base64
import io
import json
from dataclasses import dataclass, field

import numpy as np

from occupancy_client.encoding import decode_array

STATE_FREE, STATE_OCCUPIED, STATE_UNKNOWN = 0, 1, 255


@dataclass
class Grid:
    """A voxel grid answer. Arrays are None when their encoding was not requested.

    :param alpha (nx, ny, nz) float16: occupancy probability 1 - exp(-sigma).
    :param state (nx, ny, nz) uint8: 0 free, 1 occupied (alpha >= threshold), 255 unknown (outside every view).
    :param visibility (nx, ny, nz) uint8: how many source views see the voxel (0 + occupied = inferred).
    """

    origin: np.ndarray
    voxel_size: float
    shape: tuple[int, int, int]
    frame_id: str = "world"
    threshold: float = 0.5
    alpha: np.ndarray | None = None
    state: np.ndarray | None = None
    visibility: np.ndarray | None = None
    points: np.ndarray | None = None  # the server's occupied_points encoding (N, 3) float32, when requested

    @property
    def bounds_min(self) -> np.ndarray:
        return np.asarray(self.origin, dtype=np.float64)

    @property
    def bounds_max(self) -> np.ndarray:
        """Max corner of the last voxel."""
        return self.bounds_min + np.asarray(self.shape) * self.voxel_size

    @property
    def occupied(self) -> np.ndarray:
        """(nx, ny, nz) bool: state == occupied, or alpha >= threshold when only alpha was requested."""
        if self.state is not None:
            return self.state == STATE_OCCUPIED
        if self.alpha is not None:
            return self.alpha.astype(np.float32) >= self.threshold
        raise ValueError("this grid carries neither state nor alpha; request 'state_u8' or 'alpha_f16'")

    @property
    def unknown(self) -> np.ndarray:
        """(nx, ny, nz) bool: outside every source view's frustum (needs state)."""
        if self.state is None:
            raise ValueError("unknown voxels need the 'state_u8' encoding")
        return self.state == STATE_UNKNOWN

    @property
    def inferred(self) -> np.ndarray:
        """(nx, ny, nz) bool: occupied but seen by no source view, i.e. completed by the network (needs visibility)."""
        if self.visibility is None:
            raise ValueError("inferred voxels need the 'visibility_u8' encoding")
        return self.occupied & (self.visibility == 0)

    def occupied_points(self) -> np.ndarray:
        """Centres (N, 3) float64 of the occupied voxels (the server's list when it sent one)."""
        if self.points is not None:
            return self.points.astype(np.float64)
        return self.index_to_world(np.argwhere(self.occupied))

    def index_to_world(self, index) -> np.ndarray:
        """Voxel indices (N, 3) (integer or fractional) -> centres (N, 3) in metres."""
        return self.bounds_min + (np.asarray(index, dtype=np.float64) + 0.5) * self.voxel_size

    def world_to_index(self, points) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> containing voxel indices (N, 3) int64 and an inside mask (N,)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        idx = np.floor((p - self.bounds_min) / self.voxel_size).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=1)
        return idx, inside

    def centers(self) -> np.ndarray:
        """All voxel centres (nx, ny, nz, 3)."""
        axes = [self.bounds_min[a] + (np.arange(n) + 0.5) * self.voxel_size for a, n in enumerate(self.shape)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


@dataclass
class DepthMap:
    """z-depth (H, W) float32 in metres, NaN where the ray hits nothing; `rgb` (H, W, 3) uint8 if requested."""

    depth: np.ndarray
    rgb: np.ndarray | None = None
    index: int = 0
    center_world: np.ndarray | None = None

    def to_millimetres(self) -> np.ndarray:
        """(H, W) uint16 millimetres with 0 = no surface (the 16-bit depth PNG convention)."""
        mm = np.where(np.isfinite(self.depth), np.round(self.depth.astype(np.float64) * 1000.0), 0)
        return np.clip(mm, 0, 65535).astype(np.uint16)


@dataclass
class CameraEcho:
    """How the server understood a source view."""

    index: int
    name: str | None
    center_world: np.ndarray
    T_world_cam: np.ndarray
    pose_given: str


@dataclass
class OccupancyResult:
    grid: Grid | None
    depth: list[DepthMap] = field(default_factory=list)
    alpha_at_points: np.ndarray | None = None  # (N,) float32, 0 outside the workspace
    points_inside: np.ndarray | None = None  # (N,) bool
    mesh_ply: bytes | None = None
    timing_ms: dict[str, float] = field(default_factory=dict)
    request_id: str | None = None
    frame_id: str = "world"
    model: dict = field(default_factory=dict)  # {"name", "version"}
    cameras: list[CameraEcho] = field(default_factory=list)
    format: str = "json"  # which response variant carried it: "json" or "npz"

    @property
    def camera_centers(self) -> np.ndarray:
        """(V, 3) the source cameras' optical centres in the world frame, as the server understood them."""
        return np.array([c.center_world for c in self.cameras], dtype=np.float64).reshape(-1, 3)


@dataclass
class ModelInfo:
    """GET /model: the served model's manifest summary and the enforced limits (the full body is in `raw`)."""

    name: str
    version: str
    frame_id: str
    bounds_min: tuple[float, float, float]
    bounds_max: tuple[float, float, float]
    native_voxel_size: float
    image_width: int | None
    image_height: int | None
    max_views: int
    limits: dict
    eval: dict | None
    raw: dict

    @classmethod
    def from_json(cls, body: dict) -> ModelInfo:
        ws = body.get("workspace", {})
        img = body.get("image") or {}
        return cls(
            name=body["name"],
            version=body["version"],
            frame_id=body.get("frame_id", "world"),
            bounds_min=tuple(ws.get("bounds_min", (np.nan,) * 3)),
            bounds_max=tuple(ws.get("bounds_max", (np.nan,) * 3)),
            native_voxel_size=float(body.get("native_voxel_size", np.nan)),
            image_width=img.get("width"),
            image_height=img.get("height"),
            max_views=int(body.get("max_views", 0)),
            limits=dict(body.get("limits") or {}),
            eval=body.get("eval"),
            raw=body,
        )


# ---------------------------------------------------------------- decoding


def _grid(meta_voxels: dict, frame_id: str, arrays: dict[str, np.ndarray]) -> Grid:
    g = meta_voxels["grid"]
    if g.get("axis_order", "xyz") != "xyz":
        raise ValueError(f"unsupported axis_order {g.get('axis_order')!r}")
    shape = tuple(int(n) for n in g["shape"])
    grid = Grid(
        np.asarray(g["origin"], dtype=np.float64),
        float(g["voxel_size"]),
        shape,
        frame_id,
        float(meta_voxels.get("threshold", 0.5)),
        alpha=arrays.get("alpha"),
        state=arrays.get("state"),
        visibility=arrays.get("visibility"),
        points=arrays.get("occupied_points"),
    )
    for name in ("alpha", "state", "visibility"):
        a = getattr(grid, name)
        if a is not None and tuple(a.shape) != shape:
            raise ValueError(f"voxels.{name} has shape {list(a.shape)}, the grid says {list(shape)}")
    return grid


def _cameras(meta: dict) -> list[CameraEcho]:
    return [
        CameraEcho(
            int(c.get("index", i)),
            c.get("name"),
            np.asarray(c["center_world"], dtype=np.float64),
            np.asarray(c["T_world_cam"], dtype=np.float64),
            c.get("pose_given", "T_world_cam"),
        )
        for i, c in enumerate(meta.get("cameras", []))
    ]


def _result(meta: dict, grid: Grid | None, fmt: str) -> OccupancyResult:
    return OccupancyResult(
        grid=grid,
        timing_ms=dict(meta.get("timing_ms", {})),
        request_id=meta.get("request_id"),
        frame_id=meta.get("frame_id", "world"),
        model=dict(meta.get("model", {})),
        cameras=_cameras(meta),
        format=fmt,
    )


def parse_json_result(body: dict) -> OccupancyResult:
    """The application/json response body -> OccupancyResult."""
    frame = body.get("frame_id", "world")
    grid = None
    if body.get("voxels"):
        v = body["voxels"]
        arrays = {k: decode_array(v[k]) for k in ("alpha", "state", "visibility", "occupied_points") if v.get(k)}
        grid = _grid(v, frame, arrays)
    out = _result(body, grid, "json")
    for d in body.get("depth") or []:
        out.depth.append(
            DepthMap(
                decode_array(d["depth"]),
                decode_array(d["rgb"]) if d.get("rgb") else None,
                int(d.get("index", len(out.depth))),
                np.asarray(d["center_world"]) if d.get("center_world") else None,
            )
        )
    if body.get("points"):
        out.alpha_at_points = decode_array(body["points"]["alpha"])
        out.points_inside = decode_array(body["points"]["inside"]).astype(bool)
    if body.get("mesh"):
        out.mesh_ply = base64.b64decode(body["mesh"]["data"])
    return out


def parse_npz_result(data: bytes) -> OccupancyResult:
    """The application/x-npz response body -> OccupancyResult.

    Entries: voxels_<state|alpha|visibility|occupied_points>, depth_<j>, depth_<j>_rgb, points_alpha,
    points_inside, mesh_ply (uint8 PLY bytes) and meta (a JSON string with everything else).
    """
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    if "meta" not in arrays:
        raise ValueError(f"npz response without a 'meta' entry (entries: {sorted(arrays)})")
    meta = json.loads(str(arrays.pop("meta")))
    frame = meta.get("frame_id", "world")
    grid = None
    if meta.get("voxels"):
        vox = {k[len("voxels_") :]: a for k, a in arrays.items() if k.startswith("voxels_")}
        grid = _grid(meta["voxels"], frame, vox)
    out = _result(meta, grid, "npz")
    for j, d in enumerate(meta.get("depth") or []):
        index = int(d.get("index", j))
        out.depth.append(
            DepthMap(
                arrays[f"depth_{index}"],
                arrays.get(f"depth_{index}_rgb"),
                index,
                np.asarray(d["center_world"]) if d.get("center_world") else None,
            )
        )
    if "points_alpha" in arrays:
        out.alpha_at_points = arrays["points_alpha"]
        out.points_inside = arrays["points_inside"].astype(bool)
    if "mesh_ply" in arrays:
        out.mesh_ply = arrays["mesh_ply"].tobytes()
    return out
