"""The inference engine: encoder and U-Net in onnxruntime (fp32, or their int8 copies), the cost volume between
them in one compiled pass, renderer MLP in torch.

It knows nothing of HTTP. A request encodes its source views once (`encode`), then asks any mix of voxels (also
as a PointCloud2 buffer or an OctoMap tree), depth maps, point queries, a mesh, signed distance fields (`esdf`, with
point queries) and sphere clearances (`collision`) from the returned `EncodedScene`. Each method validates its
arguments (the `check_*` methods, which a caller may also run ahead of the work); an error a caller can cause raises
`EngineError` with its location in the method's own arguments (`loc`, e.g. ("views", 2, "T_world_cam")), never a
crash or a wrongly shaped result. Defaults come from the model's manifest (the voxel grid's: its cost-volume
resolution) and from the protocol (`occupancy_client.protocol`: encodings, view count, request bounds).

Fast paths (the reference path, the MLP in fp32 at every voxel and every ray sample, stays available as the
oracle of tests and the baseline of benchmarks):
  * voxels: alpha upsampled from a 2x coarser grid, the MLP re-evaluated only at voxels whose upsampling reads
    coarse values that are not all clearly free or all clearly occupied; voxels outside every source frustum are
    skipped (alpha 0, state unknown);
  * depth: ray-march the 1 cm alpha grid (computed once per request, coarse to fine) at the model's sample
    spacing with trilinear lookups, in a compiled loop (numba) that jumps over samples far from any alpha (a
    distance transform) and stops each ray at its hit; the MLP runs only at samples near voxels that are not
    clearly free or clearly occupied, batched over all rays;
  * the cost volume: volume.onnx computes it as (V, C, N) tensors; the engine runs `cost_volume_numpy`, which
    reads and reduces each voxel's samples at once, then volume.onnx's U-Net alone (`unet_graph`);
  * the MLP (`FrozenField`: weights cast once, fused linear + ReLU kernels, cache-sized batches) runs in bf16 where
    the CPU computes bf16 natively, in fp32 elsewhere. The reference path runs it in fp32 whatever the fast path
    runs (`reference_precision`), so that fast against reference measures every lever, bf16 included, against the
    model's own function.
"""

from __future__ import annotations

import io
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from threadpoolctl import threadpool_limits

from occupancy.camera import (
    Camera,
    CameraError,
    box_corners,
    compile_undistort,
    lattice_view_count,
    most_spread_views,
)
from occupancy.config import ModelConfig
from occupancy.deadline import NO_DEADLINE, Deadline
from occupancy.esdf import DistanceField, compile_esdf, signed_distance
from occupancy.formats import PointCloud2, octomap_available, octomap_bt, octomap_grid_problem, pointcloud2
from occupancy.grid import GridError, WorkspaceGrid
from occupancy.images import ImageError, decode_passes, decode_rgb, inspect_image
from occupancy.limits import EngineLimits
from occupancy.model.cost_volume import (
    compile_cost_volume,
    cost_volume_channels,
    cost_volume_numpy,
    point_colour_channels,
)
from occupancy.model.network import SourceViews, prepare_views
from occupancy.model.renderer import DensityMLP, FrozenField, NeuralField
from occupancy.model_files import (
    DEFAULT_MODEL_DIR,
    DENSITY_HEAD_FILE,
    ModelFileError,
    load_manifest,
)
from occupancy.openmp import passive_workers
from occupancy.pose_refinement import PosePrior, PoseRefinement, refine_views
from occupancy.precision import COMPUTE_PRECISIONS, ONNX_PRECISIONS, autocast, inference_dtype, resolve_precision
from occupancy.render import (
    AlphaGridMarch,
    compile_march,
    composite_weights,
    depth_rule,
    lattice_depth_maps,
    sample_rays,
    settled_upsampling,
)
from occupancy_client.protocol import (
    DEFAULT_ESDF_VOXEL_SIZE,
    DEFAULT_MAX_DISTANCE,
    DEFAULT_THRESHOLD,
    DEFAULT_UNKNOWN_AS,
    MAX_CAMERA_DISTANCE_M,
    MAX_MAX_DISTANCE,
    MAX_POINT_DISTANCE_M,
    MAX_VIEWS,
    MIN_ESDF_VOXEL_SIZE,
    MIN_MAX_DISTANCE,
    MIN_THRESHOLD,
    MIN_VIEWS,
    MIN_VOXEL_SIZE,
    STATE_FREE,
    STATE_OCCUPIED,
    STATE_UNKNOWN,
    UNKNOWN_POLICIES,
    VOXEL_ENCODINGS,
    Loc,
    field_path,
)

log = logging.getLogger(__name__)

VISIBILITY_DOWNSCALE = 4
VISIBILITY_VOXEL_SIZE = 0.01
DEPTH_GRID_VOXEL_SIZE = 0.01
RGB_MIN_WEIGHT = 1e-5  # a colour sample's compositing weight below which its colour is left out (`_render_rgb`)
# depth samples whose trilinear grid alpha is below this keep it (no MLP): on 4 eval scenes 13 % fewer MLP points
# for the standard depth map (51.3k -> 44.5k), mean |depth - reference| 0.18 -> 0.22 mm
DEPTH_MIN_EXACT_ALPHA = 0.01
# depth-map pixels between marched ones whose z-depths lie within this many sample spacings of each other take
# their interpolation (`render.fill_off_lattice`), where the lattice's rays lie within DEPTH_GRID_VOXEL_SIZE
DEPTH_FILL_TOLERANCE_SPACINGS = 2.0
LATTICE_SPACING_SAMPLES = 17  # per image axis: the pixels `lattice_spacing` measures the lattice's spacing at
WORKSPACE_LEVELS = (0.02, 0.01, 0.005)  # cached full-workspace alpha grids, each refined from the next coarser
MESH_VOXEL_SIZE = 0.01  # m: `mesh_ply` marches the whole workspace at this resolution
MLP_CHUNK_POINTS = 65536  # the renderer MLP runs in chunks of this many points, checking the deadline between


def load_density_head(model_dir: Path, manifest: dict, in_channels: int) -> DensityMLP | None:
    """The folder's distilled density head (manifest "density_head", file density.pt), or None without one."""
    spec = manifest.get("density_head")
    if spec is None:
        return None
    path = model_dir / DENSITY_HEAD_FILE
    try:
        head = DensityMLP(in_channels, int(spec["width"]), int(spec["layers"]))
        head.load_state_dict(torch.load(path, weights_only=True))
    except (KeyError, TypeError, ValueError, RuntimeError, OSError) as e:
        raise ModelFileError(path, f"not the density head manifest.json describes ({e})") from None
    return head.eval()


class EngineError(ValueError):
    """Invalid input: `loc` is where, a path into the arguments of the method that raised it (a name, or a tuple such
    as ("views", 2, "T_world_cam")), `problem` says what is wrong, and `field` is the path written out
    (``views[2].T_world_cam``)."""

    def __init__(self, loc: Loc | str, problem: str):
        self.loc: Loc = (loc,) if isinstance(loc, str) else tuple(loc)
        self.problem = problem
        super().__init__(f"{self.field}: {problem}")

    @property
    def field(self) -> str:
        return field_path(self.loc)


@dataclass
class SourceView:
    """One posed source image: RGB uint8 (H, W, 3) and its camera (any size, optional distortion)."""

    image_rgb: np.ndarray
    camera: Camera


@dataclass
class VoxelResult:
    grid: WorkspaceGrid
    alpha: np.ndarray | None = None  # (nx, ny, nz) float16
    state: np.ndarray | None = None  # (nx, ny, nz) uint8
    visibility: np.ndarray | None = None  # (nx, ny, nz) uint8
    occupied_points: np.ndarray | None = None  # (N, 3) float32 world
    pointcloud2: PointCloud2 | None = None  # the occupied centres and their alpha as a PointCloud2 buffer
    octomap_bt: bytes | None = None  # OctoMap binary tree: occupied and free leaves, unknown left out


@dataclass
class CollisionResult:
    """Spheres against a distance field: clearance (S,) float32 = distance at the centre - radius (m), colliding
    (S,) bool = clearance < 0, inside (S,) bool = centre in the field's box (outside: free, distance max_distance)."""

    field: DistanceField
    clearance: np.ndarray
    colliding: np.ndarray
    inside: np.ndarray


@dataclass
class DepthResult:
    depth_m: np.ndarray  # (H, W) float32 z-depth, NaN where D never reaches 0.5
    rgb: np.ndarray | None = None  # (H, W, 3) uint8


@dataclass
class EncodedScene:
    """The neural volume of one request plus what later outputs reuse."""

    volume: torch.Tensor
    views: SourceViews  # at the model's image size; the renderer reads their colours where the model has them
    timing_ms: dict[str, float] = field(default_factory=dict)
    cache: dict = field(default_factory=dict)
    mlp_points: int = 0  # points the renderer MLP has evaluated for this request
    deadline: Deadline = NO_DEADLINE  # checked at stage and chunk boundaries (DeadlineExceeded)
    pose_refinement: PoseRefinement | None = None  # what refining the source poses did, when asked
    source_indices: tuple[int, ...] = ()  # the given views `views` holds (OccupancyEngine.encode), in order
    # (nx * ny * nz, K) float32: the MLP's colour columns at the neural volume's voxel centres, from the cost volume
    # (`OccupancyEngine.voxel_colour_columns`); None where the model's columns are not among the cost volume's
    voxel_colours: np.ndarray | None = None

    @property
    def cameras(self) -> list[Camera]:
        """The source cameras at the model's image size (undistorted, resized)."""
        return self.views.cameras


def decode_image(data: bytes, loc: Loc | str = "image", max_pixels: int = EngineLimits.max_image_pixels) -> np.ndarray:
    """PNG/JPEG bytes -> RGB uint8 (H, W, 3), pixels as stored (`occupancy.images.decode_rgb`: size and JPEG scans
    checked before decoding); EngineError at `loc` otherwise."""
    try:
        return decode_rgb(data, max_pixels)
    except ImageError as e:
        raise EngineError(loc, e.problem) from None


def _loaded(path: Path, load):
    """load(path), with a file that does not load (truncated, not what its name says) as a ModelFileError naming
    it: checksums catch a damaged copy, not a folder written wrong."""
    try:
        return load(path)
    except ModelFileError:
        raise
    except Exception as e:  # noqa: BLE001 - onnxruntime's, onnx's and torch's load errors share no base class
        raise ModelFileError(path, f"does not load ({type(e).__name__}: {str(e)[:300]})") from None


def _beyond_reach(points: np.ndarray) -> tuple[int, str] | None:
    """(index, problem) of the first of finite points (N, 3) farther than MAX_POINT_DISTANCE_M from the origin;
    None when none is."""
    with np.errstate(over="ignore"):  # coordinates near the float64 limit: the norm is inf, beyond any limit
        distance = np.linalg.norm(points, axis=1)
    far = np.flatnonzero(distance > MAX_POINT_DISTANCE_M)
    if not len(far):
        return None
    i, d = int(far[0]), distance[far[0]]
    how_far = f"{d:.3g} m" if np.isfinite(d) else f"over {np.abs(points[i]).max():.3g} m"
    return i, f"lies {how_far} from the origin, over the limit of {MAX_POINT_DISTANCE_M:g} m"


def check_threshold(threshold: float) -> None:
    """EngineError for an occupancy threshold outside [MIN_THRESHOLD, 1] (alpha is float32: a smaller threshold
    would count alpha 0 as occupied)."""
    if not (np.isfinite(threshold) and MIN_THRESHOLD <= threshold <= 1.0):
        raise EngineError("threshold", f"must be in [{MIN_THRESHOLD:g}, 1], got {threshold}")


def _is_workspace_level(voxel_size: float) -> bool:
    """Whether `voxel_size` (m) is one of WORKSPACE_LEVELS, up to float rounding (math.isclose: np.isclose costs
    about 20 us a call)."""
    return any(math.isclose(voxel_size, level, rel_tol=1e-5, abs_tol=1e-8) for level in WORKSPACE_LEVELS)


def _centers_where(grid: WorkspaceGrid, mask: torch.Tensor) -> torch.Tensor:
    """Centres (M, 3) float32 of the voxels where mask (nx, ny, nz) bool is set, in C order (as mask indexing)."""
    return torch.from_numpy(grid.index_to_world(mask.nonzero().numpy())).float()


class _Timer:
    def __init__(self, timing: dict, key: str):
        self.timing, self.key = timing, key

    def __enter__(self):
        self.t0 = time.perf_counter()

    def __exit__(self, *exc):
        self.timing[self.key] = self.timing.get(self.key, 0.0) + 1000.0 * (time.perf_counter() - self.t0)


class OccupancyEngine:
    """Loads a model folder (manifest checked) and answers occupancy queries."""

    def __init__(
        self,
        model_dir: Path | str | None = None,
        threads: int | None = None,
        precision: str = "auto",
        limits: EngineLimits | None = None,
        onnx_precision: str = "auto",
        reference_precision: str = "fp32",
        density_head: bool = True,
    ):
        """precision: of the renderer MLP (auto: bf16 where the CPU computes it natively, else fp32).
        reference_precision: of the reference path's MLP, 'fp32' (the oracle) or 'bf16' (for benchmarks that
        separate the bf16 lever from the others).
        onnx_precision: of the exported graphs, 'fp32' (parity-tested against torch), 'int8' (the int8 copies
        the folder has, `occupancy export --int8-calibration`: the U-Net's), or 'auto' (int8 where the folder
        has it).
        density_head: answer density with the folder's distilled density head where it has one (`occupancy
        distill`); False: with the renderer MLP's own density layers, the head's teacher."""
        self.model_dir = Path(model_dir) if model_dir else DEFAULT_MODEL_DIR
        self.manifest = load_manifest(self.model_dir)
        self.check_onnx_precision(self.manifest, onnx_precision)
        int8 = self.manifest.get("int8")
        self.onnx_precision = "int8" if onnx_precision == "int8" or (onnx_precision == "auto" and int8) else "fp32"
        self.limits = limits or EngineLimits()
        self.model_max_views = self.check_max_views(self.manifest, self.limits.max_views)
        try:
            self.scene_views = self.check_scene_views(self.manifest, self.model_max_views)
        except EngineError as e:  # the folder's own value, not an argument
            raise ModelFileError(self.model_dir / "manifest.json", f"{e.field}: {e.problem}") from None
        if threads:
            torch.set_num_threads(threads)
        self.threads = torch.get_num_threads()
        if self.threads > 1 and not passive_workers():
            log.warning(
                "OMP_WAIT_POLICY is not PASSIVE: torch's OpenMP workers spin between the engine's stages and slow them "
                "(occupancy.openmp); set it in the environment, or call prefer_passive_workers() before torch loads"
            )
        # numpy's BLAS on one thread, for the whole process: the engine's numpy products are (N, 3) x (3, 3), and
        # after each threaded call OpenBLAS's workers spin for about 0.1 s, taking the cores from torch's threads
        # (a 320x240 depth map after Camera.rays: 128 -> 79 ms at 2 threads)
        threadpool_limits(1, user_api="blas")
        self.onnx_files = {n: self.onnx_file(n, self.onnx_precision) for n in ("encoder.onnx", "volume.onnx")}
        self.encoder = _loaded(self.model_dir / self.onnx_files["encoder.onnx"], self.onnx_session_of)
        ws = self.manifest["workspace"]
        self.workspace = WorkspaceGrid(
            tuple(ws["bounds_min"]), tuple(ws["bounds_max"]), self.manifest["cost_volume_voxel_size"]
        )
        manifest_path = self.model_dir / "manifest.json"
        model_config = ModelConfig.from_dict(self.manifest["model_config"], f"{manifest_path}: model_config")
        self.workspace_centre = self.workspace.centre
        self.cost_volume_centers = self.workspace.centers().astype(np.float32)  # the voxels of OccupancyNet.grid
        self.cost_volume_max_views = model_config.max_views  # the view-count channel is a share of it
        volume_file = self.model_dir / self.onnx_files["volume.onnx"]
        cost_shape = (1, cost_volume_channels(model_config.feature_channels), *self.workspace.shape)
        self.unet = _loaded(volume_file, lambda f: self.onnx_session_of(unet_graph(f, cost_shape)))
        self.unet_input_name = self.unet.get_inputs()[0].name
        self.field = NeuralField.from_config(model_config)
        _loaded(self.model_dir / "renderer.pt", lambda f: self.field.load_state_dict(torch.load(f, weights_only=True)))
        head = load_density_head(self.model_dir, self.manifest, self.field.mlp.in_channels) if density_head else None
        if head is not None:
            self.field.use_density_head(head)
        self.field.eval()
        self.precision = resolve_precision(precision, torch.device("cpu"))
        self.frozen = FrozenField(self.field, inference_dtype(self.precision))
        if reference_precision not in COMPUTE_PRECISIONS:
            raise EngineError(
                "reference_precision", f"must be one of {', '.join(COMPUTE_PRECISIONS)}, got {reference_precision!r}"
            )
        self.reference_precision = reference_precision
        self.reference_field = (
            self.frozen
            if reference_precision == self.precision
            else FrozenField(self.field, inference_dtype(reference_precision))
        )
        self.image_width = int(self.manifest["image"]["width"])
        self.image_height = int(self.manifest["image"]["height"])
        self.mean = np.asarray(self.manifest["image"]["mean"], np.float32).reshape(1, 3, 1, 1)
        self.std = np.asarray(self.manifest["image"]["std"], np.float32).reshape(1, 3, 1, 1)
        self.sample_spacing = float(self.manifest["sample_spacing"])
        compile_march()
        compile_undistort()
        compile_esdf()
        compile_cost_volume()
        lattice_view_count([np.zeros(1)] * 3, np.zeros((1, 3, 4)), np.ones((1, 2)))  # compile it (0.7 s) now

    @staticmethod
    def check_onnx_precision(manifest: dict, onnx_precision: str) -> None:
        """EngineError at onnx_precision unless it is one of ONNX_PRECISIONS, and int8 only for a model whose
        manifest lists int8 files."""
        if onnx_precision not in ONNX_PRECISIONS:
            raise EngineError("onnx_precision", f"must be one of {', '.join(ONNX_PRECISIONS)}, got {onnx_precision!r}")
        if onnx_precision == "int8" and not manifest.get("int8"):
            raise EngineError(
                "onnx_precision",
                "int8 asks for the model's int8 files, but its manifest lists no int8 files (export with "
                "--int8-calibration)",
            )

    @staticmethod
    def check_max_views(manifest: dict, max_views: int) -> int:
        """The most views the model's graphs take (its manifest's max_views); EngineError at max_views when the
        limit `max_views` is over it."""
        model_max_views = int(manifest.get("max_views", MAX_VIEWS))
        if max_views > model_max_views:
            raise EngineError("max_views", f"{max_views} is over the {model_max_views} views the model takes")
        return model_max_views

    @staticmethod
    def check_scene_views(manifest: dict, model_max_views: int) -> int:
        """The most source views a scene is built from (`encode`): the manifest's scene_views (`occupancy export`
        writes the most views a training step gave the network), without it the graphs' max_views. EngineError at
        scene_views outside 1..model_max_views."""
        views = manifest.get("scene_views", model_max_views)
        if not isinstance(views, int) or isinstance(views, bool) or not 1 <= views <= model_max_views:
            raise EngineError("scene_views", f"must be an integer in 1..{model_max_views}, got {views!r}")
        return views

    @property
    def served_graphs(self) -> str:
        """What onnxruntime runs, in words: the encoder graph, then the U-Net of the volume graph."""
        return f"{self.onnx_files['encoder.onnx']} and the U-Net of {self.onnx_files['volume.onnx']}"

    @property
    def native_voxel_size(self) -> float:
        """The model's cost-volume resolution (m): the default of every voxel grid."""
        return self.workspace.voxel_size

    def onnx_file(self, name: str, onnx_precision: str) -> str:
        """The file that serves exported graph `name` (encoder.onnx or volume.onnx) in `onnx_precision`: in int8
        the graph's int8 copy where the folder has one, else the graph itself."""
        return (self.manifest.get("int8") or {}).get("files", {}).get(name, name) if onnx_precision == "int8" else name

    def onnx_session_of(self, graph: Path | bytes):
        """An onnxruntime session of the graph file at `graph` (or of a serialized graph), tuned for this engine:
        full graph optimisation, the engine's threads, no spin-waiting."""
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.intra_op_num_threads = self.threads
        opts.inter_op_num_threads = 1
        # no spin-waiting after a run: spinning onnxruntime threads would compete with the torch stages that follow
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        return ort.InferenceSession(
            graph if isinstance(graph, bytes) else str(graph), opts, providers=["CPUExecutionProvider"]
        )

    def neural_volume(
        self, features: np.ndarray, images: np.ndarray, projection: np.ndarray, image_size: np.ndarray
    ) -> np.ndarray:
        """volume.onnx's function: features (V, C, h, w) of encoder.onnx, images (V, 3, H, W) in [0, 1] at the
        model size, projection (V, 3, 4) in their pixels, image_size (V, 2) as (W, H) -> the neural volume
        (1, volume_channels, nx, ny, nz); the cost volume in one compiled pass (`cost_volume_numpy`), then the
        graph's U-Net."""
        return self.unet_volume(self.cost_volume(features, images, projection, image_size))

    def unet_volume(self, cost: np.ndarray) -> np.ndarray:
        """The graph's U-Net: a cost volume (`cost_volume`) -> the neural volume (1, volume_channels, nx, ny, nz)."""
        return self.unet.run(None, {self.unet_input_name: cost})[0]

    def cost_volume(
        self, features: np.ndarray, images: np.ndarray, projection: np.ndarray, image_size: np.ndarray
    ) -> np.ndarray:
        """The cost volume (1, cost_volume_channels, nx, ny, nz) float32 of `neural_volume`'s inputs."""
        return cost_volume_numpy(
            features,
            images,
            projection,
            image_size,
            self.cost_volume_centers,
            self.workspace.shape,
            self.cost_volume_max_views,
        )

    @property
    def voxel_colour_width(self) -> int | None:
        """How many colour columns the renderer MLP reads, where the cost volume holds them at its voxels
        (`voxel_colour_columns`): 0 for a model that reads no colours; None for other columns (more taps, the
        view share), or where the renderer's volume box is not the cost volume's grid."""
        field = self.field
        volume_box = (field.volume_origin.numpy(), field.volume_extent.numpy())
        workspace_box = (self.workspace.origin, np.asarray(self.workspace.shape) * self.workspace.voxel_size)
        if not all(np.allclose(a, b, rtol=0.0, atol=1e-6) for a, b in zip(volume_box, workspace_box, strict=True)):
            return None  # the renderer's volume is not the cost volume's grid: its voxels are not those centres
        if not field.point_colours:
            return 0
        if field.point_colour_patch_px != 0 or field.point_colour_share_of > 0:
            return None
        return point_colour_channels()

    def voxel_colour_columns(self, cost: np.ndarray) -> np.ndarray | None:
        """The renderer MLP's colour columns at the centres of the cost volume's voxels (nx * ny * nz, K) float32,
        C order, read from `cost` (1, 2 (C + 3) + 2, nx, ny, nz): with one tap and no view share,
        `point_colour_stats` at a point is the masked mean and variance of the views' RGB there, which the cost
        volume holds for its voxels by the same projection, bilinear rule and sums (K = 0 for a model that reads no
        colours). None where `voxel_colour_width` is."""
        n = int(np.prod(self.workspace.shape))
        if self.voxel_colour_width is None:
            return None
        if self.voxel_colour_width == 0:
            return np.zeros((n, 0), np.float32)
        c = (cost.shape[1] - 2) // 2 - 3  # feature channels; the RGB mean follows them, the variances start at C + 3
        rgb = [c, c + 1, c + 2, 2 * c + 3, 2 * c + 4, 2 * c + 5]
        return np.ascontiguousarray(cost[0, rgb].reshape(len(rgb), n).T)

    # ---- source views ----

    def check_camera_placement(self, camera: Camera, loc: Loc | str = "T_world_cam") -> None:
        """EngineError at `loc` (the camera's pose) when its centre lies over MAX_CAMERA_DISTANCE_M from the box."""
        lo, hi = np.asarray(self.workspace.bounds_min), np.asarray(self.workspace.bounds_max)
        centre = camera.center_world
        distance = float(np.linalg.norm(centre - np.clip(centre, lo, hi)))
        if distance > MAX_CAMERA_DISTANCE_M:
            raise EngineError(
                loc,
                f"camera centre {np.round(centre, 3).tolist()} lies {distance:.4g} m from the workspace box; it "
                f"must be within {MAX_CAMERA_DISTANCE_M:g} m",
            )

    def encode(
        self,
        views: list[SourceView],
        timing: dict | None = None,
        deadline: Deadline = NO_DEADLINE,
        pose_prior: PosePrior | None = None,
    ) -> EncodedScene:
        """Undistort/resize the views to the model size, with `pose_prior` refine their poses from the images
        (`pose_refinement`), run encoder.onnx and `neural_volume` once. The returned scene carries `deadline` into
        every later output. The scene keeps the cost volume's colour columns at its voxels
        (`voxel_colour_columns`, 0.4 MB for the shipped model), which the coarsest alpha level reads instead of
        lookups, in a cached scene as in a request's, so that both answer alike.

        Every view is checked, but a scene is built from at most `scene_views` of them: with more, from the
        `camera.most_spread_views` around the workspace centre (the scene's `source_indices`). The shipped
        network, trained on up to 4 views, answers 8 views of one camera at evenly spaced head poses with twice
        the depth error of 3 when it reads them all (docs/engine.md, "How many views a scene is built from")."""
        timing = {} if timing is None else timing
        self.check_view_count(len(views))
        for i, v in enumerate(views):
            img = v.image_rgb
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise EngineError(("views", i, "image"), f"must be RGB uint8 (H, W, 3), got {img.dtype} {img.shape}")
            self._check_image_size((img.shape[1], img.shape[0]), v.camera, ("views", i, "image"))
            self.check_source(v.camera, ("views", i))
        source_indices = most_spread_views([v.camera for v in views], self.workspace_centre, self.scene_views)
        views = [views[i] for i in source_indices]
        deadline.check("preprocess")
        with _Timer(timing, "preprocess"):
            sv = prepare_views(
                [v.camera for v in views],
                [v.image_rgb for v in views],
                self.image_width,
                self.image_height,
                self.workspace,
            )
            images = sv.images.numpy()
        refinement = None
        if pose_prior is not None:
            deadline.check("pose_refinement")
            with _Timer(timing, "pose_refinement"):
                sv, refinement = refine_views(sv, pose_prior, deadline)
        deadline.check("encoder")
        with _Timer(timing, "encoder"):
            features = self.encoder.run(None, {"images": (images - self.mean) / self.std})[0]
        deadline.check("volume")
        with _Timer(timing, "volume"):
            cost = self.cost_volume(features, images, sv.projection.numpy(), sv.image_size.numpy())
            volume = self.unet_volume(cost)
            colours = self.voxel_colour_columns(cost)
        return EncodedScene(
            torch.from_numpy(volume),
            sv,
            timing,
            deadline=deadline,
            pose_refinement=refinement,
            source_indices=tuple(source_indices),
            voxel_colours=colours,
        )

    def scene_nbytes_estimate(self, n_views: int) -> int:
        """`scene_nbytes` of a scene of `n_views` views, known before encoding: the float32 volume (channels x
        the cost-volume grid) and its voxels' colour columns (`voxel_colour_columns`), and per view an RGB float32
        image at the model's size, its 3x4 projection and size."""
        channels = int(self.manifest["model_config"]["volume_channels"])
        volume = 4 * (channels + (self.voxel_colour_width or 0)) * int(np.prod(self.workspace.shape))
        per_view = 4 * (3 * self.image_width * self.image_height + 12 + 2)
        return volume + n_views * per_view

    def check_view_count(self, count: int) -> None:
        """EngineError at views unless `count` source views lie within MIN_VIEWS..limits.max_views."""
        if not MIN_VIEWS <= count <= self.limits.max_views:
            raise EngineError("views", f"must hold {MIN_VIEWS}..{self.limits.max_views} views, got {count}")

    def check_source(self, camera: Camera, loc: Loc = ()) -> None:
        """EngineError under `loc` (a source view: its image, T_world_cam, K, ...) for a source camera the model
        cannot use: more pixels than max_image_pixels, too far from the box, or intrinsics that leave the physical
        limits once scaled to the model's image size."""
        pixels = camera.width * camera.height
        if pixels > self.limits.max_image_pixels:
            raise EngineError(
                (*loc, "image"),
                f"{camera.width}x{camera.height} = {pixels} pixels, over the limit of {self.limits.max_image_pixels}",
            )
        self.check_camera_placement(camera, (*loc, "T_world_cam"))
        try:
            camera.resized(self.image_width, self.image_height)
        except CameraError as e:
            raise EngineError(
                (*loc, e.field),
                f"{e.problem} after resizing to the model's {self.image_width}x{self.image_height}",
            ) from None

    def check_image(self, data: bytes, camera: Camera, loc: Loc | str = "image") -> int:
        """EngineError at `loc` unless `data` is a PNG or JPEG whose header passes `inspect_image` (format, pixel
        limit, JPEG scans) and gives the camera's size; nothing is decoded. Returns what decoding it costs, its
        pixels times `decode_passes`, for `check_decode_work`."""
        try:
            size = inspect_image(data, self.limits.max_image_pixels)
        except ImageError as e:
            raise EngineError(loc, e.problem) from None
        self._check_image_size(size, camera, loc)
        return size[0] * size[1] * decode_passes(data)

    def check_decode_work(self, pixel_passes: int, loc: Loc | str = "views") -> None:
        """EngineError at `loc` when a request's images together (the sum of `check_image`'s values) cost more to
        decode than `EngineLimits.max_decode_pixel_passes`: eight progressive JPEGs of 63 tiny scans each decode
        for about 1 s apiece."""
        limit = self.limits.max_decode_pixel_passes
        if pixel_passes > limit:
            raise EngineError(
                loc,
                f"the images take {pixel_passes} pixel passes to decode (pixels times JPEG scans), over the limit "
                f"of {limit}: send fewer scans (a baseline JPEG has 1) or smaller images",
            )

    @staticmethod
    def _check_image_size(size: tuple[int, int], camera: Camera, loc: Loc | str) -> None:
        if size != (camera.width, camera.height):
            raise EngineError(
                loc, f"is {size[0]}x{size[1]} but the view declares width={camera.width}, height={camera.height}"
            )

    # ---- alpha evaluation ----

    def alpha_at(self, scene: EncodedScene, points_world: torch.Tensor, reference: bool = False) -> torch.Tensor:
        """MLP alpha (N,) float32 at world points (N, 3) (`FrozenField`), in the engine's precision, or with
        `reference` in the reference path's."""
        field = self.reference_field if reference else self.frozen
        out = []
        for s in range(0, len(points_world), MLP_CHUNK_POINTS):
            scene.deadline.check("renderer")
            chunk = points_world[s : s + MLP_CHUNK_POINTS]
            scene.mlp_points += len(chunk)
            out.append(field.alpha(scene.volume, chunk, scene.views))
        return torch.cat(out) if out else torch.zeros(0)

    def view_count(self, scene: EncodedScene, grid: WorkspaceGrid) -> torch.Tensor:
        """(nx, ny, nz) int32: number of source frusta containing each voxel centre of `grid`."""
        views = scene.views
        return torch.from_numpy(
            lattice_view_count(grid.axis_centers(), views.projection.numpy(), views.image_size.numpy())
        )

    def alpha_grid_reference(self, scene: EncodedScene, grid: WorkspaceGrid) -> torch.Tensor:
        """Reference: the MLP at every voxel centre -> alpha (nx, ny, nz) float32."""
        return self.alpha_at(scene, torch.from_numpy(grid.centers()).float(), reference=True).view(grid.shape)

    def seen_alpha(self, scene: EncodedScene, grid: WorkspaceGrid) -> tuple[torch.Tensor, torch.Tensor]:
        """The MLP at every voxel centre a source view sees: alpha (nx, ny, nz) float32 (0 where unseen) and the
        frustum view count (nx, ny, nz) int. On the neural volume's own grid, the MLP runs at every voxel, its input
        rows from the voxels and the cost volume's colour columns (`FrozenField.alpha_at_voxels`) instead of
        lookups, and the unseen ones are set to 0."""
        seen = self.view_count(scene, grid)
        if scene.voxel_colours is not None and grid == self.workspace:  # the neural volume's own voxels, all of them
            scene.deadline.check("renderer")
            scene.mlp_points += grid.num_voxels
            alpha = self.frozen.alpha_at_voxels(scene.volume, self.cost_volume_centers, scene.voxel_colours)
            alpha = alpha.view(grid.shape).masked_fill(seen == 0, 0.0)
        else:
            alpha = torch.zeros(grid.shape)
            alpha[seen > 0] = self.alpha_at(scene, _centers_where(grid, seen > 0))
        return alpha, seen

    def alpha_grid(
        self, scene: EncodedScene, grid: WorkspaceGrid, coarse_alpha: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Fast alpha (nx, ny, nz) float32 and frustum view count (nx, ny, nz) int on `grid`, coarse to fine.

        coarse_alpha: alpha on the 2x coarser grid with the same origin, when already known (else computed with
        `seen_alpha` on it).
        """
        seen_count = self.view_count(scene, grid)
        coarse = WorkspaceGrid(grid.bounds_min, tuple(grid.extent_max), 2 * grid.voxel_size)
        if coarse_alpha is None:
            coarse_alpha = self.seen_alpha(scene, coarse)[0]
        settled = settled_upsampling(coarse_alpha, grid.shape)
        # fine voxel i sits at coarse index i / 2 - 0.25: trilinear 2x upsampling, border-clamped, cropped
        nx, ny, nz = grid.shape
        up = F.interpolate(coarse_alpha.float()[None, None], scale_factor=2, mode="trilinear", align_corners=False)
        alpha = up[0, 0, :nx, :ny, :nz].contiguous()
        refine = (~settled) & (seen_count > 0)
        alpha[refine] = self.alpha_at(scene, _centers_where(grid, refine))
        alpha[seen_count == 0] = 0.0
        return alpha, seen_count

    def workspace_alpha(
        self, scene: EncodedScene, voxel_size: float
    ) -> tuple[torch.Tensor, torch.Tensor, WorkspaceGrid]:
        """Alpha and view count over the whole workspace at one of WORKSPACE_LEVELS, cached per request.

        The coarsest level is the MLP at every seen voxel centre (2 cm: finer than the smallest objects, so none
        slips between samples); each finer level refines the next coarser one, so the 1 cm voxels, the visibility
        and the depth grid share the work.
        """
        key = ("workspace_alpha", voxel_size)
        if key not in scene.cache:
            grid = self.workspace.sub_grid(voxel_size=voxel_size)
            coarser = 2 * voxel_size
            if _is_workspace_level(coarser):
                alpha, seen = self.alpha_grid(scene, grid, self.workspace_alpha(scene, coarser)[0])
            else:
                alpha, seen = self.seen_alpha(scene, grid)
            scene.cache[key] = (alpha, seen, grid)
        return scene.cache[key]

    def fast_alpha(self, scene: EncodedScene, grid: WorkspaceGrid) -> tuple[torch.Tensor, torch.Tensor]:
        """alpha_grid on `grid`, from the request's cache when it is the whole workspace at a cached level; voxels
        whose centres lie beyond the workspace (`beyond_workspace`) unseen, alpha 0."""
        if _is_workspace_level(grid.voxel_size) and grid == self.workspace.sub_grid(voxel_size=grid.voxel_size):
            alpha, seen, _ = self.workspace_alpha(scene, grid.voxel_size)
            return alpha, seen
        return self.unseen_beyond_workspace(grid, *self.alpha_grid(scene, grid))

    def beyond_workspace(self, grid: WorkspaceGrid) -> torch.Tensor | None:
        """(nx, ny, nz) bool: voxels of `grid` whose centres lie beyond the workspace box, by the rule of a point
        query (`WorkspaceGrid.contains`): the last layer of a grid whose voxel size does not divide the box; None
        where there are none."""
        lo, hi = self.workspace.bounds_min, self.workspace.bounds_max
        beyond = [torch.from_numpy((c < lo[a]) | (c > hi[a])) for a, c in enumerate(grid.axis_centers())]
        if not any(b.any() for b in beyond):
            return None
        return beyond[0][:, None, None] | beyond[1][None, :, None] | beyond[2][None, None, :]

    def unseen_beyond_workspace(
        self, grid: WorkspaceGrid, alpha: torch.Tensor, seen: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """alpha and view count (nx, ny, nz) of `grid` with its voxels beyond the workspace at 0: nothing is known
        there (a point query beyond the box answers alpha 0, inside false)."""
        beyond = self.beyond_workspace(grid)
        if beyond is not None:
            alpha, seen = alpha.clone(), seen.clone()
            alpha[beyond] = 0.0
            seen[beyond] = 0
        return alpha, seen

    # ---- outputs ----

    def _sub_grid(self, bounds_min, bounds_max, voxel_size: float) -> WorkspaceGrid:
        """`WorkspaceGrid.sub_grid` of the workspace; EngineError at the field GridError names."""
        try:
            return self.workspace.sub_grid(bounds_min, bounds_max, voxel_size)
        except GridError as e:
            raise EngineError(e.field, e.problem) from None

    def voxel_grid(self, bounds_min=None, bounds_max=None, voxel_size: float | None = None) -> WorkspaceGrid:
        """Validate a sub-box request against the workspace and the voxel limit; the default voxel size is the model's
        (`native_voxel_size`)."""
        size = self.native_voxel_size if voxel_size is None else voxel_size
        if not (np.isfinite(size) and size > 0):
            raise EngineError("voxel_size", f"must be a positive number of metres, got {size}")
        if size < MIN_VOXEL_SIZE:
            raise EngineError("voxel_size", f"must be >= {MIN_VOXEL_SIZE:g} m, got {size}")
        largest_side = float(np.max(np.subtract(self.workspace.bounds_max, self.workspace.bounds_min)))
        if size > largest_side:
            raise EngineError("voxel_size", f"must be <= {largest_side:g} m (the workspace's largest side), got {size}")
        grid = self._sub_grid(bounds_min, bounds_max, size)
        if grid.num_voxels > self.limits.max_voxels:
            raise EngineError(
                "voxel_size",
                f"the request covers {grid.num_voxels} voxels, over the limit of "
                f"{self.limits.max_voxels}; use a coarser voxel_size or a smaller box",
            )
        return grid

    def voxels(
        self,
        scene: EncodedScene,
        bounds_min=None,
        bounds_max=None,
        voxel_size: float | None = None,
        threshold: float = DEFAULT_THRESHOLD,
        encodings=("state_u8",),
        reference: bool = False,
    ) -> VoxelResult:
        """Alpha / state / visibility / occupied centres on a (sub-)grid of the workspace."""
        grid = self.check_voxels(bounds_min, bounds_max, voxel_size, threshold, encodings)
        scene.deadline.check("voxels")
        timing = scene.timing_ms
        with _Timer(timing, "voxels"):
            if reference:
                alpha, seen = self.unseen_beyond_workspace(
                    grid, self.alpha_grid_reference(scene, grid), self.view_count(scene, grid)
                )
            else:
                alpha, seen = self.fast_alpha(scene, grid)
            occupied = alpha >= threshold
            out = VoxelResult(grid)
            if "alpha_f16" in encodings:
                out.alpha = alpha.half().numpy()  # torch converts to float16 several times faster than numpy
            if "state_u8" in encodings or "octomap_bt" in encodings:
                state = torch.full(grid.shape, STATE_FREE, dtype=torch.uint8)
                state[occupied] = STATE_OCCUPIED
                state[seen == 0] = STATE_UNKNOWN
                if "state_u8" in encodings:
                    out.state = state.numpy()
            if "occupied_points" in encodings or "occupied_points_pc2" in encodings:
                centres = grid.index_to_world(np.argwhere(occupied.numpy())).astype(np.float32)
                if "occupied_points" in encodings:
                    out.occupied_points = centres
                if "occupied_points_pc2" in encodings:  # alpha in the same C order as argwhere's
                    out.pointcloud2 = pointcloud2(centres, alpha[occupied].numpy())
            if "octomap_bt" in encodings:
                out.octomap_bt = octomap_bt(state.numpy(), grid, scene.deadline.check)
        if "visibility_u8" in encodings:
            scene.deadline.check("visibility")
            with _Timer(timing, "visibility"):
                visibility = self.visibility(scene, grid).astype(np.uint8)
                beyond = self.beyond_workspace(grid)
                if beyond is not None:
                    visibility[beyond.numpy()] = 0
                out.visibility = visibility
        return out

    def check_voxels(
        self,
        bounds_min=None,
        bounds_max=None,
        voxel_size: float | None = None,
        threshold: float = DEFAULT_THRESHOLD,
        encodings=(),
    ) -> WorkspaceGrid:
        """The grid `voxels` computes on; EngineError for an unknown encoding (one of VOXEL_ENCODINGS), a threshold
        outside [MIN_THRESHOLD, 1], a box or voxel size `voxel_grid` refuses, or a grid octomap_bt cannot encode."""
        unknown = [e for e in encodings if e not in VOXEL_ENCODINGS]
        if unknown:
            raise EngineError("encoding", f"unknown encoding {unknown[0]!r}; choose from {list(VOXEL_ENCODINGS)}")
        check_threshold(threshold)
        grid = self.voxel_grid(bounds_min, bounds_max, voxel_size)
        if "octomap_bt" in encodings:
            self.check_octomap(grid)
        return grid

    def check_octomap(self, grid: WorkspaceGrid) -> None:
        """EngineError when `grid` cannot be written as an OctoMap tree (no binding, origin off OctoMap's lattice)."""
        if not octomap_available():
            raise EngineError(
                "encoding",
                "octomap_bt needs the OctoMap binding (pyoctomap, in the service extra), which this server lacks",
            )
        problem = octomap_grid_problem(grid)
        if problem:
            raise EngineError(*problem)

    def visibility(self, scene: EncodedScene, grid: WorkspaceGrid) -> np.ndarray:
        """(nx, ny, nz) int: source views whose frustum holds the voxel centre and whose predicted surface
        (D rule at the sample spacing, marched through the 1 cm workspace alpha grid) does not lie in front of
        it by more than one voxel."""
        marcher = self.workspace_march(scene, VISIBILITY_VOXEL_SIZE)
        smalls = [
            c.resized(max(c.width // VISIBILITY_DOWNSCALE, 1), max(c.height // VISIBILITY_DOWNSCALE, 1))
            for c in scene.cameras
        ]
        tol = max(grid.voxel_size, VISIBILITY_VOXEL_SIZE) + self.sample_spacing
        rays = [cam.rays() for cam in smalls]  # one march for all cameras: origins, dirs, z_scale
        t_hit, _, _ = marcher.march(np.concatenate([r[0] for r in rays]), np.concatenate([r[1] for r in rays]))
        z_hit = np.where(np.isfinite(t_hit.numpy()), t_hit.numpy() * np.concatenate([r[2] for r in rays]), np.inf)
        ends = np.cumsum([cam.width * cam.height for cam in smalls])
        return lattice_view_count(
            grid.axis_centers(),
            np.stack([c.projection_matrix for c in smalls]),
            np.array([[c.width, c.height] for c in smalls]),
            np.split(z_hit.astype(np.float32), ends[:-1]),
            tol,
        )

    def workspace_march(self, scene: EncodedScene, voxel_size: float) -> AlphaGridMarch:
        """The ray-marching structures of the workspace alpha at one of WORKSPACE_LEVELS, cached per request."""
        key = ("workspace_march", voxel_size)
        if key not in scene.cache:
            alpha, _, grid = self.workspace_alpha(scene, voxel_size)
            scene.cache[key] = AlphaGridMarch(alpha, grid, self.sample_spacing)
        return scene.cache[key]

    def depth_field(self, scene: EncodedScene):
        """What depth marching reads: the 1 cm workspace alpha grid (as an AlphaGridMarch), and the MLP itself
        (points (M, 3) -> alpha) at samples where the grid is not settled, so D is the reference's D wherever the
        grid could be off."""
        return self.workspace_march(scene, DEPTH_GRID_VOXEL_SIZE), lambda points_world: self.alpha_at(
            scene, points_world
        )

    def validate_depth_cameras(self, cameras: list[Camera], rgb: list[bool] | None = None) -> None:
        """EngineError for depth cameras over the pixel limits (all of them together, loc ("cameras",); those with
        rgb against max_rgb_pixels) or too far from the workspace (("cameras", j, "T_world_cam"))."""
        for j, c in enumerate(cameras):
            self.check_camera_placement(c, ("cameras", j, "T_world_cam"))
        pixels = sum(c.width * c.height for c in cameras)
        if pixels > self.limits.max_depth_pixels:
            raise EngineError(
                "cameras", f"{pixels} depth pixels requested, over the limit of {self.limits.max_depth_pixels}"
            )
        rgb_pixels = sum(c.width * c.height for c, r in zip(cameras, rgb or [False] * len(cameras), strict=True) if r)
        if rgb_pixels > self.limits.max_rgb_pixels:
            raise EngineError(
                "cameras",
                f"{rgb_pixels} depth pixels with rgb: true requested, over the limit of {self.limits.max_rgb_pixels}",
            )

    def depth(self, scene: EncodedScene, camera: Camera, rgb: bool = False, reference: bool = False) -> DepthResult:
        """z-depth (H, W) float32 of `camera` by the D rule at the model's sample spacing (NaN: no hit); with
        `reference`, by the reference path (the MLP at every ray sample), else `depth_maps` of the one camera."""
        if not reference:
            return self.depth_maps(scene, [camera], [rgb])[0]
        self.validate_depth_cameras([camera], [rgb])
        scene.deadline.check("depth")
        timing = scene.timing_ms
        with _Timer(timing, "depth"):
            origins, dirs, z_scale = camera.rays()
            depth = (self._depth_reference(scene, origins, dirs).numpy() * z_scale).reshape(camera.height, camera.width)
        out = DepthResult(depth.astype(np.float32))
        if rgb:
            self._add_rgb(scene, camera, out)
        return out

    def depth_maps(
        self, scene: EncodedScene, cameras: list[Camera], rgb: list[bool] | None = None
    ) -> list[DepthResult]:
        """z-depth (H, W) float32 of each of `cameras` by the D rule at the model's sample spacing (NaN: no hit),
        with its colours where rgb[i], marched together through the depth field (`depth_field`): where a camera's
        pixels are fine enough (`depth_lattice`), at the pixels of `render.image_lattice` first; each other pixel
        between lattice pixels on one surface (within DEPTH_FILL_TOLERANCE_SPACINGS sample spacings) takes their
        interpolation, between misses a miss, and is marched itself otherwise; elsewhere at every pixel
        (`render.lattice_depth_maps`). The cameras' rays march together, in calls of up to MARCH_CHUNK_RAYS rays
        (the MLP rounds of a call are shared), with the deadline checked between cameras and calls."""
        rgb = [False] * len(cameras) if rgb is None else rgb
        self.validate_depth_cameras(cameras, rgb)
        if not cameras:
            return []
        scene.deadline.check("depth")
        with _Timer(scene.timing_ms, "depth"):
            maps = lattice_depth_maps(
                cameras,
                [self.depth_lattice(c) for c in cameras],
                self._depth_field_march(scene),
                DEPTH_FILL_TOLERANCE_SPACINGS * self.sample_spacing,
                lambda: scene.deadline.check("depth"),
            )
        out = [DepthResult(depth.astype(np.float32)) for depth in maps]
        for camera, result, with_rgb in zip(cameras, out, rgb, strict=True):
            if with_rgb:
                self._add_rgb(scene, camera, result)
        return out

    def _add_rgb(self, scene: EncodedScene, camera: Camera, result: DepthResult) -> None:
        """result.rgb <- the rendered colours (H, W, 3) uint8 of `camera` (timed as render_rgb)."""
        with _Timer(scene.timing_ms, "render_rgb"):
            origins, dirs, _ = camera.rays()
            result.rgb = self._render_rgb(scene, origins, dirs).reshape(camera.height, camera.width, 3)

    def depth_every_pixel(self, scene: EncodedScene, camera: Camera) -> np.ndarray:
        """z-depth (H, W) float64 by the D rule marched through the depth field at every pixel of `camera`: what
        `depth_maps` answers where the camera is too coarse for the lattice (`depth_lattice`), and the bench's
        measure of the lattice where it is not."""
        origins, dirs, z_scale = camera.rays()
        return (self._depth_field_march(scene)(origins, dirs) * z_scale).reshape(camera.height, camera.width)

    def _depth_field_march(self, scene: EncodedScene):
        """origins, dirs (N, 3) world, unit dirs -> t_hit (N,) float32 (m; NaN: no hit): the D rule marched through
        the depth field (`depth_field`), the MLP at the samples the grid leaves unsettled."""
        marcher, exact = self.depth_field(scene)
        return lambda origins, dirs: marcher.march(origins, dirs, exact, DEPTH_MIN_EXACT_ALPHA)[0].numpy()

    def depth_lattice(self, camera: Camera) -> bool:
        """Whether `camera`'s depth maps are marched on `render.image_lattice` first: where its lattice's rays lie
        at most a depth-grid voxel apart in the workspace (`lattice_spacing`), so that what falls between them is
        finer than the grid the march reads."""
        return self.lattice_spacing(camera) <= DEPTH_GRID_VOXEL_SIZE

    def lattice_spacing(self, camera: Camera) -> float:
        """m: how far apart the rays of two pixels two apart along a row or a column of `camera` (the spacing of
        `render.image_lattice`; diagonally the gap is up to sqrt(2) times that) lie at most in the workspace: at
        the z-depth of its corner farthest from the camera, over a grid of the image's pixels, lens distortion
        included (0 where the lattice holds every pixel, inf where the whole box lies behind the camera)."""
        z_far = float(camera.project(box_corners(self.workspace.bounds_min, self.workspace.bounds_max))[1].max())
        if z_far <= 0:
            return float("inf")
        steps = []
        for axis, size in enumerate((camera.width, camera.height)):
            if size < 3:  # every row (column) on the lattice
                continue
            u = np.linspace(0.0, camera.width - 1 - 2 * (axis == 0), LATTICE_SPACING_SAMPLES)
            v = np.linspace(0.0, camera.height - 1 - 2 * (axis == 1), LATTICE_SPACING_SAMPLES)
            uv = np.stack(np.meshgrid(u, v), axis=-1).reshape(-1, 2)
            step = np.zeros(2)
            step[axis] = 2.0
            xy = camera.pixels_to_normalized(uv)
            steps.append(np.linalg.norm(camera.pixels_to_normalized(uv + step) - xy, axis=1).max())
        return z_far * max(steps, default=0.0)

    @torch.inference_mode()
    def _depth_reference(self, scene: EncodedScene, origins: np.ndarray, dirs: np.ndarray, chunk: int = 8192):
        """Reference: the MLP at every ray sample, then the D rule."""
        hits = []
        for s in range(0, len(origins), chunk):
            scene.deadline.check("depth")
            samples = sample_rays(origins[s : s + chunk], dirs[s : s + chunk], self.workspace, self.sample_spacing)
            alpha = torch.zeros(samples.valid.shape)
            alpha[samples.valid] = self.alpha_at(scene, samples.points[samples.valid], reference=True)
            hits.append(depth_rule(alpha, samples.t)[0])
        return torch.cat(hits)

    @torch.inference_mode()
    def _render_rgb(self, scene: EncodedScene, origins: np.ndarray, dirs: np.ndarray, chunk: int = 4096):
        """Rendered colour (N, 3) uint8 of the changed scene content over a black background: the MLP's colours
        at the ray samples, composited with their alpha (`composite_weights`). A sample the depth march takes as
        empty (the 1 cm workspace grid's jump field, `AlphaGridMarch.may_hold_alpha`) has alpha 0, the others the
        served alpha (`alpha_at`); the colour, the full MLP's, is evaluated only where a sample's weight (alpha
        times the transmittance before it) is at least RGB_MIN_WEIGHT, so the samples left out add at most
        RGB_MIN_WEIGHT each to a pixel."""
        march = self.workspace_march(scene, DEPTH_GRID_VOXEL_SIZE)
        out = []
        for s in range(0, len(origins), chunk):
            scene.deadline.check("render_rgb")
            samples = sample_rays(origins[s : s + chunk], dirs[s : s + chunk], self.workspace, self.sample_spacing)
            live = samples.valid & torch.from_numpy(march.may_hold_alpha(samples.points.numpy()))
            alpha = torch.zeros(samples.valid.shape)
            if live.any():
                alpha[live] = self.alpha_at(scene, samples.points[live])
            weights = composite_weights(alpha)
            needed = weights >= RGB_MIN_WEIGHT
            color = torch.zeros(*alpha.shape, 3)
            if needed.any():
                d = torch.from_numpy(dirs[s : s + chunk]).float()[:, None].expand_as(samples.points)
                with autocast(self.precision, torch.device("cpu")):
                    _, rgb = self.field.radiance(scene.volume, samples.points[needed], d[needed], scene.views)
                color[needed] = rgb.float()
            out.append((weights[..., None] * color).sum(1))
        return (torch.cat(out).clamp(0, 1) * 255).round().to(torch.uint8).numpy()

    def query(
        self, scene: EncodedScene, points_world: np.ndarray, reference: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """alpha (N,) float32 at world points (N, 3); points outside the workspace get 0 and inside=False.

        reference: the MLP in the reference path's precision."""
        pts = self.check_points(points_world, "points")
        with _Timer(scene.timing_ms, "queries"):
            inside = self.workspace.contains(pts)
            alpha = np.zeros(len(pts), np.float32)
            if inside.any():
                alpha[inside] = self.alpha_at(scene, torch.from_numpy(pts[inside]).float(), reference).numpy()
        return alpha, inside

    # ---- distance fields and collision queries ----

    def check_field_options(self, threshold: float, max_distance: float, unknown_as: str) -> None:
        """EngineError for a distance field's threshold, cap or unknown-voxel policy out of range."""
        check_threshold(threshold)
        self._check_max_distance(max_distance)
        if unknown_as not in UNKNOWN_POLICIES:
            raise EngineError("unknown_as", f"must be one of {list(UNKNOWN_POLICIES)}, got {unknown_as!r}")

    @staticmethod
    def _check_max_distance(max_distance: float) -> None:
        if not (np.isfinite(max_distance) and MIN_MAX_DISTANCE <= max_distance <= MAX_MAX_DISTANCE):
            raise EngineError(
                "max_distance", f"must be in [{MIN_MAX_DISTANCE:g}, {MAX_MAX_DISTANCE:g}] m, got {max_distance}"
            )

    def esdf_grids(
        self, bounds_min=None, bounds_max=None, voxel_size: float | None = None, max_distance=DEFAULT_MAX_DISTANCE
    ) -> tuple[WorkspaceGrid, WorkspaceGrid]:
        """Validate a distance field's box: (grid, source), the field's grid (a sub-box of the workspace at
        `voxel_size` >= MIN_ESDF_VOXEL_SIZE) and the grid its occupancy is evaluated on, the same box grown by
        max_distance on the same lattice, within the workspace (so that obstacles just outside the box count).
        Both voxel counts are checked against max_voxels before anything is allocated."""
        size = DEFAULT_ESDF_VOXEL_SIZE if voxel_size is None else voxel_size
        if not (np.isfinite(size) and size >= MIN_ESDF_VOXEL_SIZE):
            raise EngineError("voxel_size", f"must be >= {MIN_ESDF_VOXEL_SIZE:g} m, got {size}")
        self._check_max_distance(max_distance)
        grid = self.voxel_grid(bounds_min, bounds_max, size)
        v = grid.voxel_size
        reach = int(np.ceil(max_distance / v - 1e-9))
        room_lo = np.floor((grid.origin - np.asarray(self.workspace.bounds_min)) / v + 1e-6).astype(int)
        room_hi = np.floor((np.asarray(self.workspace.bounds_max) - grid.extent_max) / v + 1e-6).astype(int)
        grow_lo, grow_hi = np.clip(room_lo, 0, reach), np.clip(room_hi, 0, reach)
        if not (grow_lo.any() or grow_hi.any()):
            return grid, grid
        source = WorkspaceGrid(tuple(grid.origin - grow_lo * v), tuple(grid.extent_max + grow_hi * v), v)
        if source.num_voxels > self.limits.max_voxels:
            raise EngineError(
                "voxel_size",
                f"the field's occupancy is evaluated over its box grown by max_distance ({max_distance:g} m) "
                f"within the workspace, {source.num_voxels} voxels, over the limit of {self.limits.max_voxels}; "
                "use a coarser voxel_size, a smaller box or a smaller max_distance",
            )
        return grid, source

    def esdf(
        self,
        scene: EncodedScene,
        bounds_min=None,
        bounds_max=None,
        voxel_size: float | None = None,
        threshold: float = DEFAULT_THRESHOLD,
        max_distance: float = DEFAULT_MAX_DISTANCE,
        unknown_as: str = DEFAULT_UNKNOWN_AS,
        gradient: bool = True,
        stage: str = "esdf",
    ) -> DistanceField:
        """The signed distance field (`occupancy.esdf`'s convention: zero crossing on the faces between occupied
        and free voxels, capped at max_distance) of the thresholded fast alpha grid over a sub-box of the
        workspace; voxels no source view sees count as `unknown_as` ("occupied" or "free"). Cached per request,
        so collision queries on the same field reuse it. Timed (and deadline-checked) as `stage`."""
        self.check_field_options(threshold, max_distance, unknown_as)
        grid, source = self.esdf_grids(bounds_min, bounds_max, voxel_size, max_distance)
        key = ("esdf", grid, float(threshold), float(max_distance), unknown_as)
        cached = scene.cache.get(key)
        if cached is not None and (cached.gradient is not None or not gradient):
            return cached
        scene.deadline.check(stage)
        with _Timer(scene.timing_ms, stage):
            alpha, seen = self.fast_alpha(scene, source)
            # numpy, not torch: a torch elementwise op on a grid this size wakes its thread pool (15-35 ms on a busy
            # 2-core machine against 0.2 ms)
            occupied = alpha.numpy() >= threshold
            if unknown_as == "occupied":
                occupied |= seen.numpy() == 0
            distance, grad = signed_distance(
                occupied,
                source.voxel_size,
                max_distance,
                gradient,
                lambda _: scene.deadline.check(stage),
                self.threads,
            )
            offset = np.round((grid.origin - source.origin) / grid.voxel_size).astype(int)
            crop = tuple(slice(o, o + n) for o, n in zip(offset, grid.shape, strict=True))
            field = DistanceField(
                grid,
                source,
                np.ascontiguousarray(distance[crop]),
                None if grad is None else np.ascontiguousarray(grad[crop]),
                float(threshold),
                float(max_distance),
                unknown_as,
            )
        scene.cache[key] = field
        return field

    def check_points(self, points: np.ndarray, loc: Loc | str = "points") -> np.ndarray:
        """Query points as float64 (N, 3); EngineError at `loc` unless N x 3, finite, within MAX_POINT_DISTANCE_M of
        the origin, N <= max_points."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise EngineError(loc, f"must be an N x 3 array, got shape {list(pts.shape)}")
        if len(pts) > self.limits.max_points:
            raise EngineError(loc, f"{len(pts)} points, over the limit of {self.limits.max_points}")
        if not np.all(np.isfinite(pts)):
            raise EngineError(loc, "contains non-finite values")
        far = _beyond_reach(pts)
        if far is not None:
            raise EngineError(loc, f"point {far[0]} {far[1]}")
        return pts

    def esdf_at(
        self, scene: EncodedScene, field: DistanceField, points: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distance (N,), gradient (N, 3) and inside (N,) at world points (`DistanceField.at`: trilinear inside the
        field's box; outside it distance = max_distance, gradient 0, inside False)."""
        pts = self.check_points(points, "points")
        scene.deadline.check("esdf")
        with _Timer(scene.timing_ms, "esdf"):
            return field.at(pts, lambda _: scene.deadline.check("esdf"))

    def check_spheres(self, centers, radii, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
        """Sphere centres (S, 3) and radii (S,) as float64; EngineError at spheres (count, shape) or
        ("spheres", i, "center") / ("spheres", i, "radius") (not finite, negative, or not below max_distance: the
        field is capped there, so a larger sphere's clearance cannot be told)."""
        c = np.asarray(centers, dtype=np.float64)
        r = np.asarray(radii, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != 3 or r.shape != (len(c),):
            raise EngineError("spheres", f"need centres (S, 3) and radii (S,), got {list(c.shape)} and {list(r.shape)}")
        if len(c) > self.limits.max_spheres:
            raise EngineError("spheres", f"{len(c)} spheres, over the limit of {self.limits.max_spheres}")
        bad = np.flatnonzero(~np.all(np.isfinite(c), axis=1))
        if len(bad):
            raise EngineError(("spheres", int(bad[0]), "center"), "must be 3 finite numbers")
        far = _beyond_reach(c)
        if far is not None:
            raise EngineError(("spheres", far[0], "center"), far[1])
        bad = np.flatnonzero(~(np.isfinite(r) & (r >= 0)))
        if len(bad):
            raise EngineError(("spheres", int(bad[0]), "radius"), f"must be a finite number >= 0 m, got {r[bad[0]]}")
        bad = np.flatnonzero(r >= max_distance)
        if len(bad):
            raise EngineError(
                ("spheres", int(bad[0]), "radius"),
                f"{r[bad[0]]:g} m is not below max_distance ({max_distance:g} m), where the field is capped, so "
                "its clearance cannot be told; raise max_distance",
            )
        return c, r

    def collision(
        self,
        scene: EncodedScene,
        centers,
        radii,
        voxel_size: float | None = None,
        threshold: float = DEFAULT_THRESHOLD,
        max_distance: float = DEFAULT_MAX_DISTANCE,
        unknown_as: str = DEFAULT_UNKNOWN_AS,
    ) -> CollisionResult:
        """Signed clearance of spheres (centres (S, 3), radii (S,), m) against the distance field of the whole
        workspace at `voxel_size` (`esdf`, the same field when the request computed it already): the trilinear
        distance at each centre minus its radius; colliding where negative."""
        self.check_field_options(threshold, max_distance, unknown_as)
        c, r = self.check_spheres(centers, radii, max_distance)
        field = self.esdf(
            scene, None, None, voxel_size, threshold, max_distance, unknown_as, gradient=False, stage="collision"
        )
        scene.deadline.check("collision")
        with _Timer(scene.timing_ms, "collision"):
            clearance, colliding, inside = field.clearance(c, r, lambda _: scene.deadline.check("collision"))
        return CollisionResult(field, clearance, colliding, inside)

    def mesh_grid(self, voxel_size: float | None = None) -> WorkspaceGrid:
        """The grid `mesh_ply` marches: the whole workspace at `voxel_size` (default MESH_VOXEL_SIZE); EngineError at
        voxel_size when it is not a positive size or the grid holds over max_voxels voxels."""
        grid = self._sub_grid(None, None, MESH_VOXEL_SIZE if voxel_size is None else voxel_size)
        if grid.num_voxels > self.limits.max_voxels:
            raise EngineError(
                "voxel_size",
                f"the mesh is marched over the whole workspace at {grid.voxel_size:g} m, {grid.num_voxels} voxels, "
                f"over the limit of {self.limits.max_voxels}",
            )
        return grid

    def mesh_ply(
        self,
        scene: EncodedScene,
        threshold: float = DEFAULT_THRESHOLD,
        voxel_size: float | None = None,
        transform: np.ndarray | None = None,
    ) -> bytes:
        """Marching cubes of alpha at `threshold` over the workspace (`mesh_grid`), world-frame vertices (or, with
        `transform` (4, 4) rigid, vertices mapped by it: the caller's frame), binary PLY bytes."""
        import trimesh
        from skimage.measure import marching_cubes

        grid = self.mesh_grid(voxel_size)
        scene.deadline.check("mesh")
        with _Timer(scene.timing_ms, "mesh"):
            alpha, _ = self.fast_alpha(scene, grid)
            a = np.pad(alpha.numpy(), 1)  # closed surfaces at the workspace walls
            if a.max() < threshold:
                mesh = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
            else:
                # alpha rises into the objects: "ascent" winds the faces counter-clockwise seen from outside, so
                # their normals point out of the occupied space and a closed mesh has a positive volume
                verts, faces, _, _ = marching_cubes(
                    a, level=threshold, spacing=(grid.voxel_size,) * 3, gradient_direction="ascent"
                )
                verts = verts + grid.origin + (0.5 - 1.0) * grid.voxel_size
                if transform is not None:
                    verts = verts @ transform[:3, :3].T + transform[:3, 3]
                mesh = trimesh.Trimesh(verts, faces, process=False)
            buf = io.BytesIO()
            mesh.export(buf, file_type="ply")
        return buf.getvalue()


def unet_graph(volume_file: Path, cost_shape: tuple[int, ...]) -> bytes:
    """volume.onnx's U-Net alone, serialized: the graph from its cost volume to its output. The cost volume is the
    first tensor (in the graph's topological order) that a Reshape makes, float, of `cost_shape` (1, C, nx, ny, nz):
    the U-Net's own Reshapes (its GroupNorms) come after it. ModelFileError where the graph has no such tensor or
    the part after it reads anything else than it and the weights."""
    import onnx
    from onnx.utils import Extractor

    model = onnx.shape_inference.infer_shapes(onnx.load(str(volume_file)))
    shapes = {
        info.name: tuple(d.dim_value for d in info.type.tensor_type.shape.dim)
        for info in model.graph.value_info
        if info.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    }
    found = next(
        (
            out
            for node in model.graph.node
            if node.op_type == "Reshape"
            for out in node.output
            if shapes.get(out) == cost_shape
        ),
        None,
    )
    if found is None:
        raise ModelFileError(volume_file, f"no cost volume of shape {cost_shape} in the graph")
    unet = Extractor(model).extract_model([found], [out.name for out in model.graph.output])
    try:
        onnx.checker.check_model(unet)  # every node's inputs come from the cut, the weights or other nodes
    except onnx.checker.ValidationError as err:
        raise ModelFileError(
            volume_file, f"the graph after its cost volume {found!r} is not a U-Net alone: {err}"
        ) from None
    return unet.SerializeToString()


def camera_from_request(K, width, height, T_world_cam=None, T_cam_world=None, distortion=None, loc: Loc = ()) -> Camera:
    """Build a Camera from its fields, exactly one of the two poses; EngineError under `loc` (the camera's) names the
    field (T_world_cam, K, ...)."""
    if (T_world_cam is None) == (T_cam_world is None):
        which = "both" if T_world_cam is not None else "neither"
        raise EngineError((*loc, "T_world_cam"), f"give exactly one of T_world_cam or T_cam_world, got {which}")
    try:
        if T_world_cam is not None:
            return Camera(np.asarray(K, float), width, height, np.asarray(T_world_cam, float), distortion)
        return Camera.from_T_cam_world(np.asarray(K, float), width, height, np.asarray(T_cam_world, float), distortion)
    except CameraError as e:
        raise EngineError((*loc, e.field), e.problem) from None


def _nbytes(obj, depth: int = 0) -> int:
    """Bytes held by the arrays (numpy, torch) in `obj`, following tuples, lists, dicts and plain objects."""
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes)
    if isinstance(obj, torch.Tensor):
        return int(obj.element_size() * obj.nelement())
    if depth > 4:
        return 0
    if isinstance(obj, tuple | list):
        return sum(_nbytes(x, depth + 1) for x in obj)
    if isinstance(obj, dict):
        return sum(_nbytes(x, depth + 1) for x in obj.values())
    if hasattr(obj, "__dict__") and not isinstance(obj, type):
        return sum(_nbytes(x, depth + 1) for x in vars(obj).values())
    return 0


def scene_nbytes(scene: EncodedScene) -> int:
    """What a cached scene holds for good: the neural volume, its voxels' colour columns and the source views
    (images at the model's size, projections), measured from the arrays."""
    v = scene.views
    held = (scene.volume, scene.voxel_colours, v.images, v.projection, v.image_size)
    return sum(_nbytes(x) for x in held)


def scene_cache_nbytes(scene: EncodedScene) -> int:
    """What the outputs computed on a scene have cached on it (workspace alpha grids, ray-march structures,
    distance fields), measured from the arrays."""
    return _nbytes(scene.cache)
