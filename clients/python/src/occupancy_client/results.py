"""Typed results, decoded from either response variant (JSON with base64 arrays, or one .npz with a "meta" entry).

Grid conventions (the project's): `origin` is the min corner of voxel [0, 0, 0], voxel centres lie at
``origin + (index + 0.5) * voxel_size``, arrays are C-order over (x, y, z) in the world frame, metres.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from datetime import datetime

import numpy as np

from occupancy_client.protocol import STATE_OCCUPIED, STATE_UNKNOWN, b64decode, decode_array

# sensor_msgs/PointField datatypes -> numpy
POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


@dataclass
class PointCloud2:
    """A ROS sensor_msgs/PointCloud2 as the server sends it (its header's frame is the result's `frame_id`):
    `fields` is the PointField table ({name, offset, datatype, count}; the server's: x, y, z, alpha float32 at
    0, 4, 8, 12), `data` the raw buffer of height x width points of point_step bytes."""

    height: int
    width: int
    fields: list[dict]
    is_bigendian: bool
    point_step: int
    row_step: int
    is_dense: bool
    data: bytes

    @property
    def dtype(self) -> np.dtype:
        """The structured dtype of one point, read from the field table (count > 1 gives a sub-array)."""
        order = ">" if self.is_bigendian else "<"
        return np.dtype(
            {
                "names": [f["name"] for f in self.fields],
                "formats": [
                    (order + POINTFIELD_DTYPES[int(f["datatype"])], (int(f["count"]),))
                    if int(f["count"]) > 1
                    else order + POINTFIELD_DTYPES[int(f["datatype"])]
                    for f in self.fields
                ],
                "offsets": [int(f["offset"]) for f in self.fields],
                "itemsize": int(self.point_step),
            }
        )

    @property
    def points(self) -> np.ndarray:
        """(height * width,) structured array over `data` (e.g. ``cloud.points["x"]``, ``["alpha"]``)."""
        n = self.height * self.width
        if len(self.data) != n * self.point_step or self.row_step != self.width * self.point_step:
            raise ValueError(
                f"PointCloud2 of {self.height} x {self.width} points of {self.point_step} bytes (row_step "
                f"{self.row_step}) cannot hold {len(self.data)} bytes"
            )
        return np.frombuffer(self.data, self.dtype, count=n)

    def xyz(self) -> np.ndarray:
        """(N, 3) float64 point coordinates (m)."""
        p = self.points
        return np.stack([p["x"], p["y"], p["z"]], axis=1).astype(np.float64)

    @classmethod
    def from_json(cls, meta: dict, data: bytes) -> PointCloud2:
        return cls(
            int(meta["height"]),
            int(meta["width"]),
            [dict(f) for f in meta["fields"]],
            bool(meta["is_bigendian"]),
            int(meta["point_step"]),
            int(meta["row_step"]),
            bool(meta.get("is_dense", True)),
            data,
        )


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
    pointcloud2: PointCloud2 | None = None  # the occupied_points_pc2 encoding
    octomap_bt: bytes | None = None  # the octomap_bt encoding: an OctoMap binary tree (.bt file bytes)
    # (4, 4) the grid's pose in `frame_id` (origin at the min corner of voxel [0, 0, 0], axes along the workspace
    # frame's); None: a translation by `origin` (the model's frame). `origin`, `bounds_*` stay in the workspace frame.
    T_frame_grid: np.ndarray | None = None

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
        """Voxel indices (N, 3) (integer or fractional) -> centres (N, 3) in metres, in `frame_id`."""
        return _grid_to_frame(
            self.origin, self.T_frame_grid, (np.asarray(index, dtype=np.float64) + 0.5) * self.voxel_size
        )

    def world_to_index(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) in `frame_id` -> containing voxel indices (N, 3) int64 and an inside mask (N,)."""
        local = _frame_to_grid(self.origin, self.T_frame_grid, np.asarray(points, dtype=np.float64).reshape(-1, 3))
        idx = np.floor(local / self.voxel_size).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=1)
        return idx, inside

    def centers(self) -> np.ndarray:
        """All voxel centres (nx, ny, nz, 3), in `frame_id`."""
        return _centers(self.origin, self.T_frame_grid, self.voxel_size, self.shape)


def _pose(origin, T_frame_grid) -> np.ndarray:
    if T_frame_grid is not None:
        return np.asarray(T_frame_grid, dtype=np.float64)
    T = np.eye(4)
    T[:3, 3] = np.asarray(origin, dtype=np.float64)
    return T


def _grid_to_frame(origin, T_frame_grid, local: np.ndarray) -> np.ndarray:
    """Points (..., 3) in metres from a grid's origin along its axes -> the answer's frame."""
    T = _pose(origin, T_frame_grid)
    return local @ T[:3, :3].T + T[:3, 3]


def _frame_to_grid(origin, T_frame_grid, points: np.ndarray) -> np.ndarray:
    T = _pose(origin, T_frame_grid)
    return (points - T[:3, 3]) @ T[:3, :3]


def _centers(origin, T_frame_grid, voxel_size: float, shape) -> np.ndarray:
    axes = [(np.arange(n) + 0.5) * voxel_size for n in shape]
    return _grid_to_frame(origin, T_frame_grid, np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1))


@dataclass
class EsdfPoints:
    """Point queries on a distance field: distance (N,) float32 (m; max_distance outside the box), gradient (N, 3)
    float32 (trilinear, 0 outside), inside (N,) bool (in the field's box)."""

    distance: np.ndarray
    gradient: np.ndarray
    inside: np.ndarray


@dataclass
class DistanceField:
    """A signed distance field (ESDF) answer; voxel centres at ``origin + (index + 0.5) * voxel_size``.

    :param distance (nx, ny, nz) float32: metres, > 0 in free space, < 0 inside occupied voxels, zero on the faces
        between them (distances between voxel centres less half a voxel), capped at +-max_distance.
    :param gradient (nx, ny, nz, 3) float32: unit direction of increasing distance; 0 where capped.
    :param at_points: the answers at the request's query points, when it had some.
    :param occupancy_grid: the grid the occupancy was thresholded on (the box grown by max_distance), a dict.
    """

    origin: np.ndarray
    voxel_size: float
    shape: tuple[int, int, int]
    threshold: float
    max_distance: float
    unknown_as: str
    occupancy_grid: dict = field(default_factory=dict)
    distance: np.ndarray | None = None
    gradient: np.ndarray | None = None
    at_points: EsdfPoints | None = None
    T_frame_grid: np.ndarray | None = None  # as `Grid.T_frame_grid`; gradients are in the answer's frame

    @property
    def bounds_min(self) -> np.ndarray:
        return np.asarray(self.origin, dtype=np.float64)

    @property
    def bounds_max(self) -> np.ndarray:
        return self.bounds_min + np.asarray(self.shape) * self.voxel_size

    def centers(self) -> np.ndarray:
        """All voxel centres (nx, ny, nz, 3), in the answer's frame."""
        return _centers(self.origin, self.T_frame_grid, self.voxel_size, self.shape)


@dataclass
class CollisionResult:
    """Sphere queries against a distance field of the workspace: clearance (S,) float32 (distance at the centre
    minus the radius, m), colliding (S,) bool (clearance < 0), inside (S,) bool (centre in the field's box;
    outside counts as free); and the field's settings."""

    clearance: np.ndarray
    colliding: np.ndarray
    inside: np.ndarray
    voxel_size: float
    threshold: float
    max_distance: float
    unknown_as: str
    origin: np.ndarray | None = None
    shape: tuple[int, int, int] | None = None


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
class PoseRefinementEcho:
    """What refining a source pose did (``pose_refinement=`` in the request): status of the whole request
    ("refined", "consistent": the given poses fit as well and were kept, "too_few_matches", "rejected"), whether
    this view moved, its inlier matches, the rigid correction in its own frame (T_world_cam as used = given @
    T_given_refined), its translation (m) and rotation (degrees), the matches' robust residual after the fit and
    under the given poses (px; None without a fit), and with a ``table_plane`` its inlier matches on the table
    (None without one)."""

    status: str
    refined: bool
    matches: int
    T_given_refined: np.ndarray
    translation_m: float
    rotation_deg: float
    residual_px: float | None
    given_residual_px: float | None
    plane_matches: int | None = None


@dataclass
class CameraEcho:
    """How the server understood a source view: T_world_cam is the pose as used (refined where the request asked
    for pose_refinement); used: whether the answer was built from it (the server builds it from at most its
    model's scene_views, the ones spread out the most)."""

    index: int
    name: str | None
    center_world: np.ndarray
    T_world_cam: np.ndarray
    pose_given: str
    pose_refinement: PoseRefinementEcho | None = None
    used: bool = True


@dataclass
class OccupancyResult:
    grid: Grid | None
    depth: list[DepthMap] = field(default_factory=list)
    alpha_at_points: np.ndarray | None = None  # (N,) float32, 0 outside the workspace
    points_inside: np.ndarray | None = None  # (N,) bool
    mesh_ply: bytes | None = None
    esdf: DistanceField | None = None
    collision: CollisionResult | None = None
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
    accuracy: list[dict] = field(default_factory=list)  # per evaluated dataset (default rig, rig families), by setting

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
            accuracy=list(body.get("accuracy") or []),
            raw=body,
        )


@dataclass
class SceneRef:
    """POST /scenes: a scene cached on one server instance (`instance`) until `expires_at` (UTC)."""

    scene_id: str
    expires_at: datetime
    ttl_s: float
    memory_bytes: int  # the cached volume and views
    instance: str
    frame_id: str = "world"
    cameras: list[CameraEcho] = field(default_factory=list)
    timing_ms: dict[str, float] = field(default_factory=dict)
    raw: dict = field(default_factory=dict)

    @classmethod
    def from_json(cls, body: dict) -> SceneRef:
        return cls(
            scene_id=str(body["scene_id"]),
            expires_at=datetime.fromisoformat(str(body["expires_at"]).replace("Z", "+00:00")),
            ttl_s=float(body["ttl_s"]),
            memory_bytes=int(body["memory_bytes"]),
            instance=str(body["instance"]),
            frame_id=str(body.get("frame_id", "world")),
            cameras=_cameras(body),
            timing_ms=dict(body.get("timing_ms") or {}),
            raw=body,
        )


# ---------------------------------------------------------------- decoding


def _binary(arrays: dict, key: str, meta: dict | None) -> bytes | None:
    """A binary blob: the npz entry `key`, else base64 `data` of the JSON section `meta`."""
    if key in arrays:
        return np.asarray(arrays[key], np.uint8).tobytes()
    if meta is not None and meta.get("data") is not None:
        return b64decode(meta["data"])
    return None


def _T(grid_meta: dict) -> np.ndarray | None:
    T = grid_meta.get("T_frame_grid")
    return None if T is None else np.asarray(T, dtype=np.float64).reshape(4, 4)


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
        T_frame_grid=_T(g),
    )
    pc2 = meta_voxels.get("occupied_points_pc2")
    if pc2 is not None:
        grid.pointcloud2 = PointCloud2.from_json(pc2, _binary(arrays, "occupied_points_pc2", pc2) or b"")
    if meta_voxels.get("octomap") is not None:
        grid.octomap_bt = _binary(arrays, "octomap_bt", meta_voxels["octomap"])
    for name in ("alpha", "state", "visibility"):
        a = getattr(grid, name)
        if a is not None and tuple(a.shape) != shape:
            raise ValueError(f"voxels.{name} has shape {list(a.shape)}, the grid says {list(shape)}")
    return grid


def _pose_refinement(echo: dict | None) -> PoseRefinementEcho | None:
    if echo is None:
        return None

    def px(key: str) -> float | None:
        value = echo.get(key)
        return None if value is None else float(value)

    return PoseRefinementEcho(
        str(echo["status"]),
        bool(echo["refined"]),
        int(echo["matches"]),
        np.asarray(echo["T_given_refined"], dtype=np.float64),
        float(echo["translation_m"]),
        float(echo["rotation_deg"]),
        px("residual_px"),
        px("given_residual_px"),
        None if echo.get("plane_matches") is None else int(echo["plane_matches"]),
    )


def _cameras(meta: dict) -> list[CameraEcho]:
    return [
        CameraEcho(
            int(c.get("index", i)),
            c.get("name"),
            np.asarray(c["center_world"], dtype=np.float64),
            np.asarray(c["T_world_cam"], dtype=np.float64),
            c.get("pose_given", "T_world_cam"),
            _pose_refinement(c.get("pose_refinement")),
            bool(c.get("used", True)),
        )
        for i, c in enumerate(meta.get("cameras", []))
    ]


def _distance_field(meta: dict, arrays: dict[str, np.ndarray]) -> DistanceField:
    """meta: the response's `esdf` section; arrays by name: distance, gradient, points_distance, ..."""
    g = meta["grid"]
    shape = tuple(int(n) for n in g["shape"])
    out = DistanceField(
        np.asarray(g["origin"], dtype=np.float64),
        float(g["voxel_size"]),
        shape,
        float(meta["threshold"]),
        float(meta["max_distance"]),
        str(meta["unknown_as"]),
        dict(meta.get("occupancy_grid") or {}),
        arrays.get("distance"),
        arrays.get("gradient"),
        T_frame_grid=_T(g),
    )
    if out.distance is not None and tuple(out.distance.shape) != shape:
        raise ValueError(f"esdf.distance has shape {list(out.distance.shape)}, the grid says {list(shape)}")
    if out.gradient is not None and tuple(out.gradient.shape) != (*shape, 3):
        raise ValueError(f"esdf.gradient has shape {list(out.gradient.shape)}, the grid says {[*shape, 3]}")
    if "points_distance" in arrays:
        out.at_points = EsdfPoints(
            arrays["points_distance"], arrays["points_gradient"], arrays["points_inside"].astype(bool)
        )
    return out


def _collision(meta: dict, arrays: dict[str, np.ndarray]) -> CollisionResult:
    g = meta.get("grid") or {}
    return CollisionResult(
        arrays["clearance"],
        arrays["flag"].astype(bool),
        arrays["inside"].astype(bool),
        float(meta.get("voxel_size", g.get("voxel_size", np.nan))),
        float(meta["threshold"]),
        float(meta["max_distance"]),
        str(meta["unknown_as"]),
        np.asarray(g["origin"], dtype=np.float64) if "origin" in g else None,
        tuple(int(n) for n in g["shape"]) if "shape" in g else None,
    )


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
        out.mesh_ply = b64decode(body["mesh"]["data"])
    if body.get("esdf"):
        e = body["esdf"]
        arrays = {k: decode_array(e[k]) for k in ("distance", "gradient") if e.get(k)}
        for k, a in (e.get("points") or {}).items():
            arrays[f"points_{k}"] = decode_array(a)
        out.esdf = _distance_field(e, arrays)
    if body.get("collision"):
        c = body["collision"]
        out.collision = _collision(c, {k: decode_array(c[k]) for k in ("clearance", "flag", "inside")})
    return out


def parse_npz_result(data: bytes) -> OccupancyResult:
    """The application/x-npz response body -> OccupancyResult.

    Entries: voxels_<state|alpha|visibility|occupied_points>, voxels_occupied_points_pc2 and voxels_octomap_bt
    (uint8 bytes), depth_<j>, depth_<j>_rgb, points_alpha, points_inside, mesh_ply (uint8 PLY bytes),
    esdf_<distance|gradient|points_distance|points_gradient|points_inside>, collision_<clearance|flag|inside> and
    meta (a JSON string with everything else).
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
    if meta.get("esdf"):
        out.esdf = _distance_field(
            meta["esdf"], {k[len("esdf_") :]: a for k, a in arrays.items() if k.startswith("esdf_")}
        )
    if meta.get("collision"):
        out.collision = _collision(
            meta["collision"], {k[len("collision_") :]: a for k, a in arrays.items() if k.startswith("collision_")}
        )
    return out
