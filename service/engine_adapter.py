"""Between the HTTP layer and the engine: validated request models in, numpy results out.

It knows nothing of HTTP (no status codes, no headers) and the routes know nothing of tensors. The engine validates
every input (its `check_*` methods, run here before a request takes a compute slot, and again in the methods that
compute); this module parses what is the API's own (base64 images, the array form, the caller's frame) and maps the
engine's error locations to the API's field paths (``views[2].T_world_cam``, ``outputs.depth[0].K``,
``image_2``). Every problem a client can cause surfaces as `InputError` naming the field, raised by `prepare` (the
checks that need no pixels) or by `run` (image decoding, inside the slot).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from occupancy.camera import Camera, CameraError, FrameTransform, rotation_angle_deg, validate_pose
from occupancy.compiled import map_side_by_side
from occupancy.deadline import NO_DEADLINE, Deadline
from occupancy.engine import (
    CollisionResult,
    EncodedScene,
    EngineError,
    EngineLimits,
    OccupancyEngine,
    SourceView,
    camera_from_request,
    decode_image,
    scene_cache_nbytes,
    scene_nbytes,
)
from occupancy.esdf import DistanceField
from occupancy.formats import POINTCLOUD2_DTYPE, pointcloud2
from occupancy.grid import GridError, WorkspaceGrid
from occupancy.model_files import DEFAULT_MODEL_DIR, ModelFileError, accuracy_summary, load_manifest
from occupancy.pose_refinement import PosePrior
from occupancy_client.protocol import (
    DEFAULT_ESDF_VOXEL_SIZE,
    DEFAULT_MAX_DISTANCE,
    DEFAULT_THRESHOLD,
    DEFAULT_UNKNOWN_AS,
    ArrayError,
    Loc,
    b64decode,
    decode_array,
    field_path,
    look_at,
)
from occupancy_service.schemas import (
    CollisionSpec,
    DepthSpec,
    EsdfSpec,
    OccupancyMultipartRequest,
    OccupancyRequest,
    ViewSpec,
)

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
    "esdf",
    "collision",
)


class InputError(ValueError):
    """Invalid client input: `errors` is a list of (field, problem)."""

    def __init__(self, field_name: str, problem: str):
        super().__init__(f"{field_name}: {problem}")
        self.errors = [(field_name, problem)]


@contextmanager
def engine_errors(prefix: Loc = (), renames: Sequence[tuple[Loc, Loc]] = ()):
    """Raise an EngineError of the block as InputError naming the API's field: the first of `renames` (the start of
    an engine location -> the API's) that starts the error's loc replaces that start, then `prefix` goes in front."""
    try:
        yield
    except EngineError as e:
        loc = e.loc
        for old, new in renames:
            if loc[: len(old)] == old:
                loc = (*new, *loc[len(old) :])
                break
        raise InputError(field_path((*prefix, *loc)), e.problem) from None


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


@dataclass
class PreparedView:
    index: int
    name: str | None
    image: bytes
    camera: Camera
    pose_given: str  # the pose field the request gave: T_world_cam or T_cam_world
    image_loc: Loc  # what errors about the image name: views[i].image (JSON) or image_i (multipart)

    @property
    def renames(self) -> tuple[tuple[Loc, Loc], ...]:
        return _view_renames(self.index, self.pose_given, self.image_loc)


def _view_renames(index: int, pose_given: str, image_loc: Loc) -> tuple[tuple[Loc, Loc], ...]:
    """The engine's locations of source view `index`'s image and pose -> the request's fields."""
    loc = ("views", index)
    return ((*loc, "image"), image_loc), ((*loc, "T_world_cam"), (*loc, pose_given))


@dataclass
class VoxelPlan:
    grid: WorkspaceGrid
    threshold: float
    encodings: tuple[str, ...]


@dataclass
class FieldPlan:
    """A distance field's settings: grid (the field's box) and source (the box grown by max_distance, where the
    occupancy is evaluated)."""

    grid: WorkspaceGrid
    source: WorkspaceGrid
    threshold: float
    max_distance: float
    unknown_as: str


@dataclass
class EsdfPlan:
    field: FieldPlan
    encodings: tuple[str, ...]
    points: np.ndarray | None = None


@dataclass
class CollisionPlan:
    field: FieldPlan
    centers: np.ndarray  # (S, 3)
    radii: np.ndarray  # (S,)


@dataclass
class PreparedRequest:
    """A request that passed every check that does not need the pixels."""

    frame_id: str
    views: list[PreparedView]
    voxels: VoxelPlan | None = None
    depth: list[tuple[Camera, bool]] = field(default_factory=list)
    points: np.ndarray | None = None
    mesh: bool = False
    esdf: EsdfPlan | None = None
    collision: CollisionPlan | None = None
    timing_ms: dict[str, float] = field(default_factory=dict)
    frame: FrameTransform = field(default_factory=FrameTransform.identity)  # poses and points came in this frame
    pose_prior: PosePrior | None = None  # refine the source poses under this prior (request field pose_refinement)


@dataclass
class InferenceResult:
    prepared: PreparedRequest
    cameras: list[dict]
    voxels: dict | None = None  # grid (WorkspaceGrid), threshold, and arrays by encoding
    depth: list[dict] = field(default_factory=list)
    points_alpha: np.ndarray | None = None
    points_inside: np.ndarray | None = None
    mesh_ply: bytes | None = None
    esdf: DistanceField | None = None
    esdf_encodings: tuple[str, ...] = ()
    esdf_points: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # distance, gradient, inside
    collision: CollisionResult | None = None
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
        self.native_voxel_size = self.engine.native_voxel_size

    @staticmethod
    def verify(model_dir: Path | str | None, onnx_precision: str = "auto") -> dict:
        """Read the manifest and verify every checksum (ModelFileError names the bad file), and that the engine can
        serve it in `onnx_precision` (ModelFileError naming the setting, e.g. int8 for a folder without int8 files)."""
        model_dir = Path(model_dir) if model_dir else DEFAULT_MODEL_DIR
        manifest = load_manifest(model_dir)
        try:
            OccupancyEngine.check_onnx_precision(manifest, onnx_precision)
        except EngineError as e:  # the engine's argument is the setting of the same name
            raise ModelFileError(model_dir / "manifest.json", f"{e.field.upper()}: {e.problem}") from None
        return manifest

    @property
    def limits(self) -> EngineLimits:
        return self.engine.limits

    # ---------------------------------------------------------------- checks before compute

    def prepare(
        self, req: OccupancyRequest | OccupancyMultipartRequest, images: list[bytes] | None = None
    ) -> PreparedRequest:
        """Validate everything but the pixels. `images`: raw bytes per view (multipart); None for JSON (base64)."""
        out = self.prepare_views(req, images)
        return self.prepare_outputs(req.outputs, out)

    def prepare_views(self, req, images: list[bytes] | None = None) -> PreparedRequest:
        """Validate the frame and the views of a request (POST /occupancy or POST /scenes), but not the pixels."""
        t0 = time.perf_counter()
        frame = self.frame(req.frame_id, req.T_frame_workspace)
        with engine_errors():
            self.engine.check_view_count(len(req.views))
        views = []
        pixel_passes = 0
        for i, v in enumerate(req.views):
            cam, given = self._camera(v, ("views", i), frame)
            image_loc = ("views", i, "image") if images is None else (f"image_{i}",)
            renames = _view_renames(i, given, image_loc)
            with engine_errors(renames=renames):
                self.engine.check_source(cam, ("views", i))  # the declared size first: nothing decoded before
            if images is None:
                try:
                    data = b64decode(v.image, field_path(image_loc))
                except ArrayError as e:
                    raise InputError(e.field, e.problem) from None
            else:
                data = images[i]
            with engine_errors(renames=renames):
                pixel_passes += self.engine.check_image(data, cam, ("views", i, "image"))
            views.append(PreparedView(i, v.name, data, cam, given, image_loc))
        with engine_errors():
            self.engine.check_decode_work(pixel_passes)
        spec = req.pose_refinement
        prior = None
        if spec is not None:
            plane = None
            if spec.table_plane is not None:
                try:
                    plane = frame.plane_in(spec.table_plane, "pose_refinement.table_plane")
                except CameraError as e:
                    raise InputError(e.field, e.problem) from None
            prior = PosePrior(spec.position_sigma_m, spec.rotation_sigma_deg, plane)
        out = PreparedRequest(req.frame_id, views, frame=frame, pose_prior=prior)
        out.timing_ms["decode"] = 1000.0 * (time.perf_counter() - t0)
        return out

    def frame(self, frame_id: str, T_frame_workspace) -> FrameTransform:
        """The request's frame: the model's own without T_frame_workspace (frame_id must then be the model's),
        else the caller's frame `frame_id` with the workspace's pose in it."""
        if T_frame_workspace is None:
            if frame_id != self.frame_id:
                raise InputError(
                    "frame_id",
                    f"must be {self.frame_id!r}, the frame the model's workspace is defined in, or give "
                    f"T_frame_workspace (the workspace's pose in {frame_id!r}); got {frame_id!r}",
                )
            return FrameTransform.identity(frame_id)
        try:
            frame = FrameTransform.from_request(frame_id, T_frame_workspace)
        except CameraError as e:
            raise InputError(e.field, e.problem) from None
        if frame_id == self.frame_id and not np.allclose(frame.T_frame_workspace, np.eye(4), atol=1e-9):
            raise InputError(
                "frame_id",
                f"names the model's own frame {self.frame_id!r}, but T_frame_workspace is not the identity: name "
                "the frame the poses are given in (e.g. base_link)",
            )
        return frame

    def prepare_outputs(self, outputs, out: PreparedRequest) -> PreparedRequest:
        """Validate `outputs` (an OutputsSpec, or None for the default grid) into `out`'s plans."""
        eng = self.engine
        if outputs is None:  # the default: a state grid of the whole workspace at the native resolution
            with engine_errors(("outputs", "voxels")):
                out.voxels = VoxelPlan(eng.check_voxels(), DEFAULT_THRESHOLD, ("state_u8",))
            return out
        if outputs.voxels is not None:
            vx = outputs.voxels
            encodings = tuple(dict.fromkeys(vx.encoding))
            with engine_errors(("outputs", "voxels")):
                grid = eng.check_voxels(vx.bounds_min, vx.bounds_max, vx.voxel_size, vx.threshold, encodings)
            out.voxels = VoxelPlan(grid, vx.threshold, encodings)
        frame = out.frame
        given = []
        for j, d in enumerate(outputs.depth):
            cam, pose = self._camera(d, ("outputs", "depth", j), frame)
            out.depth.append((cam, d.rgb))
            given.append(pose)
        if out.depth:
            renames = [(("cameras", j, "T_world_cam"), ("outputs", "depth", j, pose)) for j, pose in enumerate(given)]
            with engine_errors(renames=[*renames, (("cameras",), ("outputs", "depth"))]):
                eng.validate_depth_cameras([c for c, _ in out.depth], [r for _, r in out.depth])
        if outputs.points is not None:
            out.points = self._points(outputs.points, ("outputs", "points"), frame)
        if outputs.esdf is not None:
            out.esdf = self._esdf(outputs.esdf, frame)
        if outputs.collision is not None:
            out.collision = self._collision(outputs.collision, outputs.esdf, frame)
        if outputs.mesh:  # marched over the whole workspace at the engine's mesh resolution: no field to change
            with engine_errors(renames=[(("voxel_size",), ("outputs", "mesh"))]):
                eng.mesh_grid()
            out.mesh = True
        return out

    def _camera(self, spec: ViewSpec | DepthSpec, loc: Loc, frame: FrameTransform) -> tuple[Camera, str]:
        """The camera at `loc` of the request in the workspace frame, from a pose given in the request's frame, and
        the name of the pose field given."""
        T_world_cam, T_cam_world = spec.T_world_cam, spec.T_cam_world
        given = "T_world_cam" if T_world_cam is not None else "T_cam_world"
        try:
            if not frame.is_identity and (T_world_cam is None) != (T_cam_world is None):
                pose = validate_pose(T_world_cam if T_world_cam is not None else T_cam_world, field_path((*loc, given)))
                if T_world_cam is not None:
                    T_world_cam = frame.pose_in(pose)
                else:
                    T_cam_world = frame.inverse_pose_in(pose)
            with engine_errors():
                cam = camera_from_request(
                    spec.K, spec.width, spec.height, T_world_cam, T_cam_world, spec.distortion, loc
                )
        except CameraError as e:
            raise InputError(e.field, e.problem) from None
        return cam, given

    def _field(self, bounds_min, bounds_max, voxel_size, threshold, max_distance, unknown_as, prefix: Loc) -> FieldPlan:
        with engine_errors(prefix):
            self.engine.check_field_options(threshold, max_distance, unknown_as)
            grid, source = self.engine.esdf_grids(bounds_min, bounds_max, voxel_size, max_distance)
        return FieldPlan(grid, source, threshold, max_distance, unknown_as)

    def _esdf(self, spec: EsdfSpec, frame: FrameTransform) -> EsdfPlan:
        prefix = ("outputs", "esdf")
        plan = EsdfPlan(
            self._field(
                spec.bounds_min,
                spec.bounds_max,
                spec.voxel_size,
                spec.threshold,
                spec.max_distance,
                spec.unknown_as,
                prefix,
            ),
            tuple(dict.fromkeys(spec.encoding)),
        )
        if spec.points is not None:
            plan.points = self._points(spec.points, (*prefix, "points"), frame)
        return plan

    def _collision(self, spec: CollisionSpec, esdf: EsdfSpec | None, frame: FrameTransform) -> CollisionPlan:
        """The field's settings default to the request's ESDF's, else to the ESDF defaults; it covers the whole
        workspace."""

        def setting(name: str, default):
            given = getattr(spec, name)
            if given is not None:
                return given
            return getattr(esdf, name) if esdf is not None else default

        prefix = ("outputs", "collision")
        field_plan = self._field(
            None,
            None,
            setting("voxel_size", DEFAULT_ESDF_VOXEL_SIZE),
            setting("threshold", DEFAULT_THRESHOLD),
            setting("max_distance", DEFAULT_MAX_DISTANCE),
            setting("unknown_as", DEFAULT_UNKNOWN_AS),
            prefix,
        )
        centers = np.array([s.center for s in spec.spheres], np.float64).reshape(-1, 3)
        radii = np.array([s.radius for s in spec.spheres], np.float64)
        with engine_errors(prefix):  # in the request's frame, before the transform
            self.engine.check_spheres(centers, radii, field_plan.max_distance)
        return CollisionPlan(field_plan, frame.points_in(centers), radii)

    def _points(self, points, loc: Loc, frame: FrameTransform) -> np.ndarray:
        """Points (N, 3) float64 in the workspace frame from the request's (a nested list or the array form, in the
        request's frame), checked by the engine before they are transformed."""
        if isinstance(points, list):
            pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        else:
            try:
                pts = decode_array(points.model_dump())
            except ArrayError as e:
                raise InputError(field_path((*loc, e.field)), e.problem) from None
            if pts.dtype.kind not in "iuf":
                raise InputError(field_path((*loc, "dtype")), f"must be a numeric dtype, got {pts.dtype.name}")
            if pts.ndim != 2 or pts.shape[1] != 3:
                raise InputError(field_path((*loc, "shape")), f"must be [N, 3], got {list(pts.shape)}")
        with engine_errors():
            pts = self.engine.check_points(pts, loc)
        return frame.points_in(pts)

    # ---------------------------------------------------------------- compute

    def encode(self, req: PreparedRequest, deadline: Deadline = NO_DEADLINE) -> tuple[EncodedScene, dict]:
        """Decode the images and encode the views (blocking; call in a thread): the scene and the timing so far."""
        timing = dict(req.timing_ms)
        eng = self.engine
        t0 = time.perf_counter()

        def decode(v) -> np.ndarray:
            deadline.check("decode")
            with engine_errors(renames=v.renames):
                return decode_image(v.image, ("views", v.index, "image"), self.limits.max_image_pixels)

        images = map_side_by_side(decode, req.views)  # the decoders release the GIL; a deadline check before each
        sources = [SourceView(rgb, v.camera) for rgb, v in zip(images, req.views, strict=True)]
        timing["decode"] = timing.get("decode", 0.0) + 1000.0 * (time.perf_counter() - t0)
        try:
            with engine_errors(renames=[r for v in req.views for r in v.renames]):
                scene = eng.encode(sources, timing, deadline, req.pose_prior)
        except (CameraError, GridError) as e:
            log.warning("engine rejected geometry after prepare", extra={"fields": {"error": str(e)}})
            raise InputError("views", f"{e.field}: {e.problem}") from None
        return scene, timing

    def run(self, req: PreparedRequest, deadline: Deadline = NO_DEADLINE) -> InferenceResult:
        """Decode the images, encode the views once, compute the requested outputs (blocking; call in a thread).
        DeadlineExceeded once `deadline` has passed, at the next stage or chunk boundary."""
        t_start = time.perf_counter()
        scene, timing = self.encode(req, deadline)
        result = self.compute(scene, req, self.echoes(req, scene), timing)
        timing["compute"] = 1000.0 * (time.perf_counter() - t_start)
        return result

    def query(
        self, scene: EncodedScene, req: PreparedRequest, cameras: list[dict], deadline: Deadline
    ) -> InferenceResult:
        """The outputs of `req` on a cached scene (blocking; the caller holds the scene's lock): the scene carries
        this request's deadline and timing while it computes."""
        t_start = time.perf_counter()
        timing = dict(req.timing_ms)
        scene.deadline, scene.timing_ms = deadline, timing
        try:
            result = self.compute(scene, req, cameras, timing)
        finally:
            scene.deadline, scene.timing_ms = NO_DEADLINE, {}
        timing["compute"] = 1000.0 * (time.perf_counter() - t_start)
        return result

    def compute(self, scene: EncodedScene, req: PreparedRequest, cameras: list[dict], timing: dict) -> InferenceResult:
        """The outputs `req` plans, on an encoded scene. The engine checks its arguments again; `prepare_outputs`
        makes its errors unreachable, and they are still client errors, named like those of `prepare_outputs`."""
        eng = self.engine
        result = InferenceResult(req, cameras, timing_ms=timing)
        try:
            if req.voxels is not None:
                p = req.voxels
                g = p.grid
                with engine_errors(("outputs", "voxels")):
                    vr = eng.voxels(scene, g.bounds_min, g.bounds_max, g.voxel_size, p.threshold, p.encodings)
                result.voxels = {
                    "grid": vr.grid,
                    "threshold": p.threshold,
                    "state": vr.state,
                    "alpha": vr.alpha,
                    "visibility": vr.visibility,
                    "occupied_points": vr.occupied_points,
                    "pointcloud2": vr.pointcloud2,
                    "octomap_bt": vr.octomap_bt,
                }
            if req.depth:
                with engine_errors(renames=[(("cameras",), ("outputs", "depth"))]):
                    maps = eng.depth_maps(scene, [cam for cam, _ in req.depth], [rgb for _, rgb in req.depth])
                for j, ((cam, _), d) in enumerate(zip(req.depth, maps, strict=True)):
                    result.depth.append({"index": j, "camera": cam, "depth": d.depth_m, "rgb": d.rgb})
            if req.points is not None:
                with engine_errors(("outputs",)):
                    result.points_alpha, result.points_inside = eng.query(scene, req.points)
            if req.mesh:
                with engine_errors(renames=[(("voxel_size",), ("outputs", "mesh"))]):
                    result.mesh_ply = eng.mesh_ply(
                        scene, transform=None if req.frame.is_identity else req.frame.T_frame_workspace
                    )
            if req.esdf is not None:
                p = req.esdf
                f = p.field
                with engine_errors(("outputs", "esdf")):
                    result.esdf = eng.esdf(
                        scene,
                        f.grid.bounds_min,
                        f.grid.bounds_max,
                        f.grid.voxel_size,
                        f.threshold,
                        f.max_distance,
                        f.unknown_as,
                        gradient="gradient_f32" in p.encodings or p.points is not None,
                    )
                    if p.points is not None:
                        result.esdf_points = eng.esdf_at(scene, result.esdf, p.points)
                result.esdf_encodings = p.encodings
            if req.collision is not None:
                c = req.collision
                f = c.field
                with engine_errors(("outputs", "collision")):
                    result.collision = eng.collision(
                        scene, c.centers, c.radii, f.grid.voxel_size, f.threshold, f.max_distance, f.unknown_as
                    )
        except (CameraError, GridError) as e:  # geometry the checks in `prepare` did not foresee
            log.warning("engine rejected geometry after prepare", extra={"fields": {"error": str(e)}})
            raise InputError("views", f"{e.field}: {e.problem}") from None
        for stage in TIMING_STAGES:
            timing.setdefault(stage, 0.0)
        self._to_frame(result, req.frame)
        return result

    @staticmethod
    def _to_frame(result: InferenceResult, frame: FrameTransform) -> None:
        """Express the workspace-frame outputs in the request's frame: points and directions transformed (cached
        arrays copied, never changed), distances, clearances, depth maps and grids' arrays as they are (a grid's
        pose goes with its geometry, `FrameTransform.grid_pose`)."""
        for d in result.depth:
            d["center"] = frame.points_out(d["camera"].center_world)
        if frame.is_identity:
            return
        v = result.voxels
        if v is not None:
            if v["occupied_points"] is not None:
                v["occupied_points"] = frame.points_out(v["occupied_points"])
            if v["pointcloud2"] is not None:
                pc = np.frombuffer(v["pointcloud2"].data, POINTCLOUD2_DTYPE)
                xyz = frame.points_out(np.stack([pc["x"], pc["y"], pc["z"]], axis=1))
                v["pointcloud2"] = pointcloud2(xyz, pc["alpha"])
        if result.esdf is not None and result.esdf.gradient is not None:
            result.esdf = dataclasses.replace(result.esdf, gradient=frame.vectors_out(result.esdf.gradient))
        if result.esdf_points is not None:
            distance, gradient, inside = result.esdf_points
            result.esdf_points = (distance, frame.vectors_out(gradient), inside)

    @staticmethod
    def echoes(req: PreparedRequest, scene: EncodedScene) -> list[dict]:
        """The source views as understood, in the request's frame: their poses as used (refined where the scene
        refined them), what the refinement did and whether the scene was built from them."""
        refinement = scene.pose_refinement
        position = {given: k for k, given in enumerate(scene.source_indices)}
        out = []
        for i, v in enumerate(req.views):
            camera = v.camera
            k = position.get(i)
            echo: dict = {"index": v.index, "name": v.name, "used": k is not None}
            if refinement is not None and k is not None:
                T = refinement.T_given_refined[k]
                camera = camera.perturbed(T)
                echo["pose_refinement"] = {
                    "status": refinement.status,
                    "refined": refinement.refined[k],
                    "matches": refinement.matches[k],
                    "T_given_refined": T.tolist(),
                    "translation_m": float(np.linalg.norm(T[:3, 3])),
                    "rotation_deg": rotation_angle_deg(T),
                    "residual_px": _finite_or_none(refinement.residual_px),
                    "given_residual_px": _finite_or_none(refinement.given_residual_px),
                    "plane_matches": None if refinement.plane_matches is None else refinement.plane_matches[k],
                }
            echo["center_world"] = req.frame.points_out(camera.center_world).tolist()
            echo["T_world_cam"] = req.frame.pose_out(camera.T_world_cam).tolist()
            echo["pose_given"] = v.pose_given
            out.append(echo)
        return out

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
        eng.voxels(scene, encodings=("state_u8", "visibility_u8"))
        eng.depth(scene, cam.resized(max(w // 8, 1), max(h // 8, 1)))
        eng.query(scene, np.array([centre, lo, hi]))
        field = eng.esdf(scene, voxel_size=self.native_voxel_size)
        eng.esdf_at(scene, field, np.array([centre, lo, hi]))
        eng.collision(scene, [centre], [0.01], voxel_size=self.native_voxel_size)
        return timing

    def scene_nbytes_estimate(self, n_views: int) -> int:
        """What a scene of `n_views` views will hold once encoded (checked against the scene memory bound first)."""
        return self.engine.scene_nbytes_estimate(n_views)

    @staticmethod
    def scene_nbytes(scene: EncodedScene) -> int:
        return scene_nbytes(scene)

    @staticmethod
    def scene_cache_nbytes(scene: EncodedScene) -> int:
        return scene_cache_nbytes(scene)

    @staticmethod
    def drop_scene_cache(scene: EncodedScene) -> None:
        scene.cache.clear()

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
            "max_views": self.engine.model_max_views,
            "scene_views": self.engine.scene_views,
            "files": m["files"],
            "training": m.get("training"),
            "eval": m.get("eval"),
            "accuracy": accuracy_summary(m),
            "precision": self.engine.precision,
            "onnx_precision": self.engine.onnx_precision,
            "threads": self.engine.threads,
            "manifest": m,
        }
