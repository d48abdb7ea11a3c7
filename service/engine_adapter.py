"""Between the HTTP layer and the engine: validated request models in, numpy results out.

It knows nothing of HTTP (no status codes, no headers) and the routes know nothing of tensors. Every problem a
client can cause surfaces as `InputError` naming the field (``views[2].T_world_cam``), raised either by `prepare`
(cheap checks, run before a request takes a compute slot) or by `run` (image decoding, inside the slot).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from occupancy.camera import Camera, CameraError, look_at
from occupancy.deadline import NO_DEADLINE, Deadline
from occupancy.engine import EngineError, EngineLimits, OccupancyEngine, SourceView, camera_from_request, decode_image
from occupancy.grid import GridError, WorkspaceGrid
from occupancy.images import ImageError, inspect_image
from occupancy.model_files import DEFAULT_MODEL_DIR, ModelFileError, load_manifest
from service.arrays import ArrayError, b64decode, decode_array
from service.schemas import DepthSpec, OccupancyMultipartRequest, OccupancyRequest, ViewSpec

log = logging.getLogger("occupancy.service")

TIMING_STAGES = (
    "decode",
    "preprocess",
    "encoder",
    "volume",
    "voxels",
    "visibility",
    "depth",
    "render_rgb",
    "queries",
    "mesh",
)


class InputError(ValueError):
    """Invalid client input: `errors` is a list of (field, problem)."""

    def __init__(self, field_name: str, problem: str):
        super().__init__(f"{field_name}: {problem}")
        self.errors = [(field_name, problem)]


def _engine_field(prefix: str, e: EngineError) -> InputError:
    return InputError(f"{prefix}{e.field}", e.problem)


@dataclass
class PreparedView:
    index: int
    name: str | None
    image: bytes
    camera: Camera
    pose_given: str


@dataclass
class VoxelPlan:
    grid: WorkspaceGrid
    threshold: float
    encodings: tuple[str, ...]


@dataclass
class PreparedRequest:
    """A request that passed every check that does not need the pixels."""

    frame_id: str
    views: list[PreparedView]
    voxels: VoxelPlan | None = None
    depth: list[tuple[Camera, bool]] = field(default_factory=list)
    points: np.ndarray | None = None
    mesh: bool = False
    timing_ms: dict[str, float] = field(default_factory=dict)


@dataclass
class InferenceResult:
    prepared: PreparedRequest
    cameras: list[dict]
    voxels: dict | None = None  # grid (WorkspaceGrid), threshold, and arrays by encoding
    depth: list[dict] = field(default_factory=list)
    points_alpha: np.ndarray | None = None
    points_inside: np.ndarray | None = None
    mesh_ply: bytes | None = None
    timing_ms: dict[str, float] = field(default_factory=dict)


class EngineAdapter:
    """Owns one OccupancyEngine; thread-safe for concurrent `run` calls (each request has its own scene)."""

    def __init__(
        self,
        model_dir: Path | str | None,
        threads: int,
        precision: str,
        limits: EngineLimits,
        onnx_precision: str = "auto",
    ):
        self.model_dir = Path(model_dir) if model_dir else DEFAULT_MODEL_DIR
        self.engine = OccupancyEngine(
            self.model_dir, threads=threads, precision=precision, limits=limits, onnx_precision=onnx_precision
        )
        self.manifest = self.engine.manifest
        self.frame_id = str(self.manifest.get("frame_id", "world"))
        self.native_voxel_size = float(self.manifest["cost_volume_voxel_size"])

    @staticmethod
    def verify(model_dir: Path | str | None, onnx_precision: str = "auto") -> dict:
        """Read the manifest and verify every checksum (ModelFileError names the bad file), and that the folder
        has the int8 files when `onnx_precision` asks for them."""
        model_dir = Path(model_dir) if model_dir else DEFAULT_MODEL_DIR
        manifest = load_manifest(model_dir)
        if onnx_precision == "int8" and not manifest.get("int8"):
            raise ModelFileError(
                model_dir / "manifest.json",
                "lists no int8 files, but ONNX_PRECISION=int8 asks for them (export with --int8-calibration)",
            )
        return manifest

    @property
    def limits(self) -> EngineLimits:
        return self.engine.limits

    # ---------------------------------------------------------------- checks before compute

    def prepare(
        self, req: OccupancyRequest | OccupancyMultipartRequest, images: list[bytes] | None = None
    ) -> PreparedRequest:
        """Validate everything but the pixels. `images`: raw bytes per view (multipart); None for JSON (base64)."""
        t0 = time.perf_counter()
        if req.frame_id != self.frame_id:
            raise InputError(
                "frame_id",
                f"must be {self.frame_id!r}, the frame the model's workspace is defined in; got {req.frame_id!r}",
            )
        if not 1 <= len(req.views) <= self.limits.max_views:
            raise InputError("views", f"must hold 1..{self.limits.max_views} views, got {len(req.views)}")
        views = []
        for i, v in enumerate(req.views):
            cam, given = self._camera(v, f"views[{i}].")
            where = f"views[{i}].image"
            if v.width * v.height > self.limits.max_image_pixels:
                raise InputError(
                    where,
                    f"{v.width}x{v.height} = {v.width * v.height} pixels, over the limit of "
                    f"{self.limits.max_image_pixels}",
                )
            if images is None:
                try:
                    data = b64decode(v.image, where)
                except ArrayError as e:
                    raise InputError(where, e.problem) from None
            else:
                data = images[i]
                where = f"image_{i}"
            self._check_image_header(data, v, where)
            try:
                self.engine.check_source_camera(cam, f"views[{i}].")
            except EngineError as e:
                raise InputError(e.field, e.problem) from None
            views.append(PreparedView(i, v.name, data, cam, given))
        out = PreparedRequest(req.frame_id, views)
        out.timing_ms["decode"] = 1000.0 * (time.perf_counter() - t0)

        outputs = req.outputs
        if outputs is None:  # the default: a state grid of the whole workspace at the native resolution
            out.voxels = VoxelPlan(
                self._grid(None, None, self.native_voxel_size, "outputs.voxels."), 0.5, ("state_u8",)
            )
            return out
        if outputs.voxels is not None:
            vx = outputs.voxels
            size = self.native_voxel_size if vx.voxel_size is None else vx.voxel_size
            grid = self._grid(vx.bounds_min, vx.bounds_max, size, "outputs.voxels.")
            out.voxels = VoxelPlan(grid, vx.threshold, tuple(dict.fromkeys(vx.encoding)))
        for j, d in enumerate(outputs.depth):
            cam, _ = self._camera(d, f"outputs.depth[{j}].")
            out.depth.append((cam, d.rgb))
        if out.depth:
            try:
                self.engine.validate_depth_cameras([c for c, _ in out.depth], [r for _, r in out.depth])
            except EngineError as e:
                raise InputError(e.field, e.problem) from None
        if outputs.points is not None:
            out.points = self._points(outputs.points)
        if outputs.mesh:
            self._grid(None, None, None, "outputs.mesh.")
            out.mesh = True
        return out

    def _camera(self, spec: ViewSpec | DepthSpec, prefix: str) -> tuple[Camera, str]:
        try:
            cam = camera_from_request(
                spec.K,
                spec.width,
                spec.height,
                spec.T_world_cam,
                spec.T_cam_world,
                spec.distortion,
                field_prefix=prefix,
            )
        except EngineError as e:
            raise InputError(e.field, e.problem) from None
        return cam, ("T_world_cam" if spec.T_world_cam is not None else "T_cam_world")

    def _check_image_header(self, data: bytes, v: ViewSpec, where: str) -> None:
        try:
            size = inspect_image(data, self.limits.max_image_pixels)
        except ImageError as e:
            raise InputError(where, e.problem) from None
        if size != (v.width, v.height):
            raise InputError(where, f"is {size[0]}x{size[1]} but the view declares width={v.width}, height={v.height}")

    def _grid(self, bounds_min, bounds_max, voxel_size, prefix: str) -> WorkspaceGrid:
        try:
            return self.engine.voxel_grid(bounds_min, bounds_max, voxel_size)
        except EngineError as e:
            raise InputError(f"{prefix}{e.field}", e.problem) from None

    def _points(self, points) -> np.ndarray:
        where = "outputs.points"
        if isinstance(points, list):
            pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        else:
            try:
                arr = decode_array(points.dtype, points.shape, points.data)
            except ArrayError as e:
                raise InputError(f"{where}.{e.field}", e.problem) from None
            if arr.dtype.kind not in "iuf":
                raise InputError(f"{where}.dtype", f"must be a numeric dtype, got {arr.dtype.name}")
            if arr.ndim != 2 or arr.shape[1] != 3:
                raise InputError(f"{where}.shape", f"must be [N, 3], got {list(arr.shape)}")
            pts = arr.astype(np.float64)
        if len(pts) > self.limits.max_points:
            raise InputError(where, f"{len(pts)} points, over the limit of {self.limits.max_points}")
        if not np.all(np.isfinite(pts)):
            raise InputError(where, "contains non-finite values")
        return pts

    # ---------------------------------------------------------------- compute

    def run(self, req: PreparedRequest, deadline: Deadline = NO_DEADLINE) -> InferenceResult:
        """Decode the images, encode the views once, compute the requested outputs (blocking; call in a thread).
        DeadlineExceeded once `deadline` has passed, at the next stage or chunk boundary."""
        t_start = time.perf_counter()
        timing = dict(req.timing_ms)
        eng = self.engine
        t0 = time.perf_counter()
        sources = []
        for v in req.views:
            where = f"views[{v.index}].image"
            deadline.check("decode")
            try:
                rgb = decode_image(v.image, where, self.limits.max_image_pixels)
            except EngineError as e:
                raise InputError(e.field, e.problem) from None
            if (rgb.shape[1], rgb.shape[0]) != (v.camera.width, v.camera.height):
                raise InputError(
                    where,
                    f"decodes to {rgb.shape[1]}x{rgb.shape[0]} but the view declares "
                    f"width={v.camera.width}, height={v.camera.height}",
                )
            sources.append(SourceView(rgb, v.camera))
        timing["decode"] = timing.get("decode", 0.0) + 1000.0 * (time.perf_counter() - t0)
        try:
            scene = eng.encode(sources, timing, deadline)
            result = InferenceResult(req, [self._echo(v) for v in req.views], timing_ms=timing)
            if req.voxels is not None:
                p = req.voxels
                g = p.grid
                vr = eng.voxels(scene, g.bounds_min, g.bounds_max, g.voxel_size, p.threshold, p.encodings)
                result.voxels = {
                    "grid": vr.grid,
                    "threshold": p.threshold,
                    "state": vr.state,
                    "alpha": vr.alpha,
                    "visibility": vr.visibility,
                    "occupied_points": vr.occupied_points,
                }
            for j, (cam, rgb) in enumerate(req.depth):
                d = eng.depth(scene, cam, rgb=rgb)
                result.depth.append({"index": j, "camera": cam, "depth": d.depth_m, "rgb": d.rgb})
            if req.points is not None:
                result.points_alpha, result.points_inside = eng.query(scene, req.points)
            if req.mesh:
                result.mesh_ply = eng.mesh_ply(scene)
        except EngineError as e:  # the checks in `prepare` should make this unreachable; still a client error
            raise InputError(e.field, e.problem) from None
        except (CameraError, GridError) as e:  # geometry the checks in `prepare` did not foresee
            log.warning("engine rejected geometry after prepare", extra={"fields": {"error": str(e)}})
            raise InputError("views", f"{e.field}: {e.problem}") from None
        for stage in TIMING_STAGES:
            timing.setdefault(stage, 0.0)
        timing["compute"] = 1000.0 * (time.perf_counter() - t_start)
        return result

    @staticmethod
    def _echo(v: PreparedView) -> dict:
        return {
            "index": v.index,
            "name": v.name,
            "center_world": v.camera.center_world.tolist(),
            "T_world_cam": v.camera.T_world_cam.tolist(),
            "pose_given": v.pose_given,
        }

    # ---------------------------------------------------------------- start-up

    def warmup(self) -> dict[str, float]:
        """One small end-to-end inference on a synthetic view (exercises every output path)."""
        eng = self.engine
        ws = eng.workspace
        lo, hi = np.asarray(ws.bounds_min), np.asarray(ws.bounds_max)
        centre = (lo + hi) / 2
        eye = centre + np.array([-(hi[0] - lo[0]) * 1.2, 0.0, (hi[2] - lo[2]) * 1.5])
        w, h = eng.image_width, eng.image_height
        f = 0.5 * w / np.tan(np.deg2rad(35))
        K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
        cam = Camera(K, w, h, look_at(eye, centre))
        rgb = np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)
        timing: dict[str, float] = {}
        scene = eng.encode([SourceView(rgb, cam)], timing)
        eng.voxels(scene, voxel_size=self.native_voxel_size, encodings=("state_u8", "visibility_u8"))
        eng.depth(scene, cam.resized(max(w // 8, 1), max(h // 8, 1)))
        eng.query(scene, np.array([centre, lo, hi]))
        return timing

    def model_info(self) -> dict:
        m = self.manifest
        return {
            "name": m["name"],
            "version": m["version"],
            "frame_id": self.frame_id,
            "workspace": {
                "bounds_min": list(m["workspace"]["bounds_min"]),
                "bounds_max": list(m["workspace"]["bounds_max"]),
            },
            "native_voxel_size": self.native_voxel_size,
            "sample_spacing": float(m["sample_spacing"]),
            "image": {"width": self.engine.image_width, "height": self.engine.image_height},
            "max_views": int(m.get("max_views", self.limits.max_views)),
            "files": m["files"],
            "training": m.get("training"),
            "eval": m.get("eval"),
            "precision": self.engine.precision,
            "onnx_precision": self.engine.onnx_precision,
            "threads": self.engine.threads,
            "manifest": m,
        }
