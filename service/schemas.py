"""Request and response models of the HTTP API (pydantic v2). They describe the wire format only.

Geometry follows CONVENTIONS.md: world frame in metres (x forward, y left, z up), OpenCV optical camera frame,
`T_world_cam` maps camera to world coordinates, 4x4 and 3x3 matrices are row-major nested lists.
Checks that need the model (workspace box, limits, pose rigidity, image decoding) happen in the engine adapter,
which reports them in the same error format.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag

from occupancy.engine import EngineLimits
from service.arrays import DTYPES

ENCODINGS = ("alpha_f16", "state_u8", "visibility_u8", "occupied_points")
MAX_VIEWS = 8
MAX_IMAGE_SIDE = 16384

# A 48 x 27 PNG used by the documentation examples (it decodes; the scene is meaningless).
EXAMPLE_PNG_B64 = (
    "iVBORw0KGgoAAAANSUhEUgAAADAAAAAbCAIAAAC1C5slAAAAVElEQVRIx2NkYGhgZWAYPIiFgZNhUIFRB406aNRBg9RBeV9WEFRzjieCjiH0hQg1nIMt"
    "ykYdNOqgUQeNOmjUQQPooEkVEcQ0kEebH6MOGnXQIHQQANYxCPCILdS+AAAAAElFTkSuQmCC"
)
EXAMPLE_K = [[41.569219, 0.0, 24.0], [0.0, 41.569219, 13.5], [0.0, 0.0, 1.0]]
EXAMPLE_T_WORLD_CAM = [
    [0.0, -0.540758, 0.841178, -0.7],
    [-1.0, 0.0, 0.0, 0.0],
    [0.0, -0.841178, -0.540758, 0.55],
    [0.0, 0.0, 0.0, 1.0],
]

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3, description="(x, y, z) in metres")]
Row3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
Row4 = Annotated[list[FiniteFloat], Field(min_length=4, max_length=4)]
Matrix3 = Annotated[list[Row3], Field(min_length=3, max_length=3)]
Matrix4 = Annotated[list[Row4], Field(min_length=4, max_length=4)]


class ApiModel(BaseModel):
    """Unknown fields are rejected (a misspelt `T_world_cam` must not be silently ignored); numbers must be finite."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


# ---------------------------------------------------------------- requests


class ArrayInput(ApiModel):
    """An n-d array: `data` is the base64 of the little-endian, C-order bytes of `dtype` with `shape`."""

    model_config = ConfigDict(
        json_schema_extra={"examples": [{"dtype": "float32", "shape": [1, 3], "data": "AAAAAAAAAAAAAIA+"}]}
    )
    dtype: Literal[DTYPES] = Field(description="numpy dtype name")
    shape: list[Annotated[int, Field(ge=0, le=2**31)]] = Field(max_length=8, description="array shape")
    data: str = Field(description="base64 of the little-endian C-order bytes")


class CameraSpec(ApiModel):
    """A pinhole camera: intrinsics, image size, optional OpenCV distortion and exactly one of the two poses."""

    K: Matrix3 = Field(
        description="3x3 row-major intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in pixels; pixel (0, 0) is the "
        "centre of the top-left pixel",
        examples=[EXAMPLE_K],
    )
    width: int = Field(ge=1, le=MAX_IMAGE_SIDE, description="image width in pixels", examples=[48])
    height: int = Field(ge=1, le=MAX_IMAGE_SIDE, description="image height in pixels", examples=[27])
    T_world_cam: Matrix4 | None = Field(
        default=None,
        description="4x4 row-major rigid pose of the optical frame: p_world = T_world_cam @ p_cam. "
        "Give exactly one of T_world_cam and T_cam_world.",
        examples=[EXAMPLE_T_WORLD_CAM],
    )
    T_cam_world: Matrix4 | None = Field(
        default=None,
        description="4x4 row-major inverse pose (COLMAP / Open3D 'extrinsic'): p_cam = T_cam_world @ p_world",
    )
    distortion: list[FiniteFloat] | None = Field(
        default=None,
        min_length=4,
        max_length=8,
        description="OpenCV coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]): 4, 5 or 8 numbers",
    )


class ViewSpec(CameraSpec):
    """A source view without its pixels (multipart requests send the image as the file part `image_<index>`)."""

    name: str | None = Field(default=None, max_length=200, description="optional label, echoed back")


class View(ViewSpec):
    """A posed source image."""

    image: str = Field(
        min_length=1,
        description="base64 PNG or JPEG (a `data:image/png;base64,` prefix is accepted); its size must equal "
        "width x height",
        examples=[EXAMPLE_PNG_B64],
    )


class VoxelsSpec(ApiModel):
    """A voxel grid over the workspace box or a sub-box of it (origin = bounds_min, axes x, y, z)."""

    bounds_min: Vec3 | None = Field(default=None, description="min corner (m); default: the workspace's")
    bounds_max: Vec3 | None = Field(default=None, description="max corner (m); default: the workspace's")
    voxel_size: FiniteFloat | None = Field(
        default=None, gt=0, description="edge length (m), >= 0.002; default: the model's native resolution"
    )
    threshold: FiniteFloat = Field(default=0.5, gt=0, le=1, description="alpha at or above which a voxel is occupied")
    encoding: list[Literal[ENCODINGS]] = Field(
        default=["state_u8"],
        min_length=1,
        max_length=4,
        description="alpha_f16: alpha float16 (nx, ny, nz); state_u8: 0 free, 1 occupied, 255 unknown; "
        "visibility_u8: number of source views that see each voxel; occupied_points: centres (N, 3) float32",
    )


class DepthSpec(CameraSpec):
    """A camera to render a z-depth map for (any size and pose)."""

    rgb: bool = Field(default=False, description="also render the colour of the changed scene content")


Points = Annotated[
    Annotated[list[Vec3], Field(max_length=EngineLimits.max_points), Tag("nested_list")]
    | Annotated[ArrayInput, Tag("array_form")],
    Discriminator(lambda v: "array_form" if isinstance(v, dict) else "nested_list"),
]


class OutputsSpec(ApiModel):
    """What to compute from the encoded views. Everything is optional; an empty object asks only for the echo."""

    voxels: VoxelsSpec | None = Field(default=None, description="a voxel grid")
    depth: list[DepthSpec] = Field(default=[], max_length=16, description="depth maps, one per camera")
    points: Points | None = Field(
        default=None,
        description="world points (N x 3) to query alpha at: a nested list or the array form with shape [N, 3]",
    )
    mesh: bool = Field(default=False, description="marching-cubes mesh of alpha = 0.5 at 1 cm, binary PLY")


class OccupancyRequestBase(ApiModel):
    frame_id: str = Field(
        default="world", min_length=1, max_length=100, description="frame of all poses; must be the model's frame"
    )
    outputs: OutputsSpec | None = Field(
        default=None, description="omitted or null: a state_u8 grid of the whole workspace at the native resolution"
    )


class OccupancyRequest(OccupancyRequestBase):
    """POST /occupancy as application/json."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "views": [
                        {
                            "image": EXAMPLE_PNG_B64,
                            "K": EXAMPLE_K,
                            "width": 48,
                            "height": 27,
                            "T_world_cam": EXAMPLE_T_WORLD_CAM,
                        }
                    ],
                    "frame_id": "world",
                    "outputs": {
                        "voxels": {"voxel_size": 0.02, "encoding": ["state_u8", "alpha_f16"]},
                        "points": [[0.0, 0.0, 0.05], [0.1, 0.2, 0.1]],
                    },
                }
            ]
        }
    )
    views: list[View] = Field(min_length=1, max_length=MAX_VIEWS, description="1..8 posed source images")


class OccupancyMultipartRequest(OccupancyRequestBase):
    """The `request` part of a multipart/form-data POST /occupancy: views without `image`; the image of view i is
    the file part `image_<i>`."""

    views: list[ViewSpec] = Field(min_length=1, max_length=MAX_VIEWS, description="1..8 views, without images")


# ---------------------------------------------------------------- responses


class Array(BaseModel):
    """An n-d array: `data` is the base64 of the little-endian, C-order bytes of `dtype` with `shape`."""

    dtype: Literal[DTYPES]
    shape: list[int]
    data: str


class GridGeometry(BaseModel):
    """Voxel centres lie at origin + (index + 0.5) * voxel_size; arrays are C-order over (x, y, z)."""

    origin: list[float] = Field(description="min corner of voxel [0, 0, 0] (m)")
    voxel_size: float = Field(description="edge length (m)")
    shape: list[int] = Field(description="(nx, ny, nz)")
    axis_order: Literal["xyz"] = "xyz"


class VoxelsOut(BaseModel):
    grid: GridGeometry
    threshold: float
    state: Array | None = Field(default=None, description="uint8 (nx, ny, nz): 0 free, 1 occupied, 255 unknown")
    alpha: Array | None = Field(default=None, description="float16 (nx, ny, nz) occupancy probability")
    visibility: Array | None = Field(default=None, description="uint8 (nx, ny, nz): source views seeing the voxel")
    occupied_points: Array | None = Field(default=None, description="float32 (N, 3) centres of occupied voxels")


class CameraEcho(BaseModel):
    """How the service understood a camera, in the world frame."""

    index: int
    name: str | None = None
    center_world: list[float] = Field(description="optical centre (x, y, z) in the world frame (m)")
    T_world_cam: list[list[float]] = Field(description="the pose as used (4x4, camera -> world)")
    pose_given: Literal["T_world_cam", "T_cam_world"] = Field(description="which pose field the request used")


class DepthOut(BaseModel):
    index: int
    width: int
    height: int
    center_world: list[float]
    depth: Array = Field(description="float32 (height, width) z-depth in metres, NaN where no surface")
    rgb: Array | None = Field(default=None, description="uint8 (height, width, 3)")


class PointsOut(BaseModel):
    alpha: Array = Field(description="float32 (N,) alpha at the points (0 outside the workspace)")
    inside: Array = Field(description="bool (N,) whether each point lies in the workspace box")


class MeshOut(BaseModel):
    format: Literal["ply"] = "ply"
    data: str = Field(description="base64 of a binary PLY, world-frame vertices in metres")
    bytes: int


class ModelRef(BaseModel):
    name: str
    version: str


class OccupancyResponse(BaseModel):
    """Arrays come in the array form; with `Accept: application/x-npz` the same arrays come as one .npz file."""

    request_id: str
    frame_id: str
    model: ModelRef
    cameras: list[CameraEcho] = Field(description="the source views as understood")
    voxels: VoxelsOut | None = None
    depth: list[DepthOut] = []
    points: PointsOut | None = None
    mesh: MeshOut | None = None
    timing_ms: dict[str, float] = Field(
        description="milliseconds per stage: decode, preprocess, encoder, volume, voxels, visibility, depth, "
        "render_rgb, queries, mesh, total"
    )


class ErrorItem(BaseModel):
    field: str = Field(description="path of the offending input, e.g. views[2].T_world_cam", examples=["views[0].K"])
    problem: str = Field(description="what is wrong with it")


class ErrorResponse(BaseModel):
    detail: list[ErrorItem]
    request_id: str


class HealthResponse(BaseModel):
    status: str


class ModelInfo(BaseModel):
    """The served model: manifest (name, version, workspace, sha256 of each file, evaluation figures) and the limits."""

    name: str
    version: str
    frame_id: str
    workspace: dict[str, list[float]] = Field(description="bounds_min and bounds_max (m)")
    native_voxel_size: float = Field(description="the model's cost-volume resolution (m); the default output grid")
    sample_spacing: float
    image: dict[str, Any] = Field(description="the size the model resizes every view to")
    max_views: int
    files: dict[str, dict[str, Any]] = Field(description="sha256 and size of each model file, verified at start")
    training: dict[str, Any] | None = None
    eval: dict[str, Any] | None = None
    limits: dict[str, int | float] = Field(
        description="enforced limits (body bytes, views, pixels, voxels, points, ..., request_timeout_s)"
    )
    precision: str = Field(description="of the renderer MLP: bf16 or fp32")
    onnx_precision: str = Field(
        description="of the exported graphs in onnxruntime: fp32, or int8 (the model's int8 copy of the U-Net)"
    )
    threads: int
    manifest: dict[str, Any] = Field(description="the full manifest.json")
