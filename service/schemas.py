"""Request and response models of the HTTP API (pydantic v2). They describe the wire format only.

Geometry follows CONVENTIONS.md: world frame in metres (x forward, y left, z up), OpenCV optical camera frame,
`T_world_cam` maps camera to world coordinates, 4x4 and 3x3 matrices are row-major nested lists.
The constants of the wire format (encodings, view-count bounds, limits) are the protocol's
(`occupancy_client.protocol`), shared with the client. Checks that need the model (workspace box, limits, pose
rigidity, image decoding) are the engine's; the engine adapter reports them in the same error format.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, field_validator

from occupancy.limits import EngineLimits
from occupancy_client.protocol import (
    DEFAULT_ESDF_VOXEL_SIZE,
    DEFAULT_MAX_DISTANCE,
    DEFAULT_POSE_SIGMA_DEG,
    DEFAULT_POSE_SIGMA_M,
    DEFAULT_THRESHOLD,
    DEFAULT_UNKNOWN_AS,
    DTYPES,
    ESDF_ENCODINGS,
    MAX_DEPTH_CAMERAS,
    MAX_IMAGE_SIDE,
    MAX_MAX_DISTANCE,
    MAX_POSE_SIGMA_DEG,
    MAX_POSE_SIGMA_M,
    MAX_VIEWS,
    MIN_ESDF_VOXEL_SIZE,
    MIN_MAX_DISTANCE,
    MIN_POSE_SIGMA_DEG,
    MIN_POSE_SIGMA_M,
    MIN_THRESHOLD,
    MIN_VIEWS,
    MIN_VOXEL_SIZE,
    UNKNOWN_POLICIES,
    VOXEL_ENCODINGS,
)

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
Vec3 = Annotated[
    list[FiniteFloat], Field(fail_fast=True, min_length=3, max_length=3, description="(x, y, z) in metres")
]
Row3 = Annotated[list[FiniteFloat], Field(fail_fast=True, min_length=3, max_length=3)]
Row4 = Annotated[list[FiniteFloat], Field(fail_fast=True, min_length=4, max_length=4)]
Matrix3 = Annotated[list[Row3], Field(fail_fast=True, min_length=3, max_length=3)]
Matrix4 = Annotated[list[Row4], Field(fail_fast=True, min_length=4, max_length=4)]
Threshold = Annotated[FiniteFloat, Field(ge=MIN_THRESHOLD, le=1)]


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
    shape: list[Annotated[int, Field(ge=0, le=2**31)]] = Field(fail_fast=True, max_length=8, description="array shape")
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
        fail_fast=True,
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
        default=None,
        ge=MIN_VOXEL_SIZE,
        description=f"edge length (m), {MIN_VOXEL_SIZE:g} .. the workspace's largest side; default: the model's native "
        "resolution",
    )
    threshold: Threshold = Field(default=DEFAULT_THRESHOLD, description="alpha at or above which a voxel is occupied")
    encoding: list[Literal[VOXEL_ENCODINGS]] = Field(
        default=["state_u8"],
        fail_fast=True,
        min_length=1,
        max_length=len(VOXEL_ENCODINGS),
        description="alpha_f16: alpha float16 (nx, ny, nz); state_u8: 0 free, 1 occupied, 255 unknown; "
        "visibility_u8: number of source views that see each voxel; occupied_points: centres (N, 3) float32; "
        "occupied_points_pc2: the occupied centres and their alpha as a ROS PointCloud2 buffer (x, y, z, alpha "
        "float32, little endian, point_step 16); octomap_bt: an OctoMap binary tree (.bt) at the voxel size, "
        "occupied and free leaves, unknown left out (needs bounds_min on OctoMap's lattice: a whole number of "
        "voxels from the world origin)",
    )


class DepthSpec(CameraSpec):
    """A camera to render a z-depth map for (any size and pose)."""

    rgb: bool = Field(default=False, description="also render the colour of the changed scene content")


Points = Annotated[
    Annotated[list[Vec3], Field(fail_fast=True, max_length=EngineLimits.max_points), Tag("nested_list")]
    | Annotated[ArrayInput, Tag("array_form")],
    Discriminator(lambda v: "array_form" if isinstance(v, dict) else "nested_list"),
]

# A JSON body's arrays ("[") and commas, counted before it is parsed (routes.parse_json_body): max_points points in
# the nested form, in outputs.points and outputs.esdf.points together (an array and three commas a point; the parser
# takes 1.7 s for a million of them on 2 cores, and two million ran past the 5 s deadline), the collision spheres
# at their limit (five commas a sphere), and JSON_OTHER for the rest of a request (8 views and 16 depth cameras
# with their matrices, boxes, encodings and names: several times what a valid request can hold).
JSON_OTHER = 16_384
JSON_MAX_ARRAYS = EngineLimits.max_points + EngineLimits.max_spheres + JSON_OTHER
JSON_MAX_COMMAS = 3 * EngineLimits.max_points + 5 * EngineLimits.max_spheres + JSON_OTHER
# and its colons: an object's every key has one (two keys a sphere); a refused unknown key costs an error each
JSON_MAX_COLONS = 2 * EngineLimits.max_spheres + JSON_OTHER


UnknownAs = Literal[UNKNOWN_POLICIES]
MaxDistance = Annotated[FiniteFloat, Field(ge=MIN_MAX_DISTANCE, le=MAX_MAX_DISTANCE)]
EsdfVoxelSize = Annotated[FiniteFloat, Field(ge=MIN_ESDF_VOXEL_SIZE)]


class EsdfSpec(ApiModel):
    """A Euclidean signed distance field (ESDF) over the workspace box or a sub-box of it (origin = bounds_min, axes
    x, y, z), from the occupancy thresholded at `threshold`; see docs/api.md for the sign and zero-crossing
    convention."""

    bounds_min: Vec3 | None = Field(default=None, description="min corner (m); default: the workspace's")
    bounds_max: Vec3 | None = Field(default=None, description="max corner (m); default: the workspace's")
    voxel_size: EsdfVoxelSize = Field(
        default=DEFAULT_ESDF_VOXEL_SIZE,
        description=f"edge length (m), {MIN_ESDF_VOXEL_SIZE:g} .. the workspace's largest side; the box grown by "
        "max_distance (within the workspace) must hold at most max_voxels voxels",
    )
    threshold: Threshold = Field(default=DEFAULT_THRESHOLD, description="alpha at or above which a voxel is occupied")
    max_distance: MaxDistance = Field(
        default=DEFAULT_MAX_DISTANCE, description="cap (m): distances lie in [-max_distance, max_distance]"
    )
    unknown_as: UnknownAs = Field(
        default=DEFAULT_UNKNOWN_AS,
        description="what voxels seen by no source view (state 255) count as: occupied (the safe default) or free",
    )
    encoding: list[Literal[ESDF_ENCODINGS]] = Field(
        default=list(ESDF_ENCODINGS),
        fail_fast=True,
        max_length=len(ESDF_ENCODINGS),
        description="distance_f32: signed distance float32 (nx, ny, nz) in metres; gradient_f32: float32 "
        "(nx, ny, nz, 3), the unit direction of increasing distance (0 where capped); [] for point queries only",
    )
    points: Points | None = Field(
        default=None,
        description="points (N x 3, the request's frame) to interpolate distance and gradient at (trilinear; "
        "outside the box: distance = max_distance, gradient 0, inside false)",
    )


class Sphere(ApiModel):
    """A sphere of the robot's collision model, as cuRobo and MoveIt approximate links."""

    center: Vec3 = Field(description="centre (x, y, z) in the request's frame (m)")
    radius: FiniteFloat = Field(ge=0, le=MAX_MAX_DISTANCE, description="radius (m); must be below max_distance")


class CollisionSpec(ApiModel):
    """Clearance of spheres against the distance field of the whole workspace. The field's settings default to
    those of `outputs.esdf` when the request has one (the same field is then computed once when that covers the
    whole workspace), else to that section's defaults."""

    spheres: list[Sphere] = Field(
        fail_fast=True,
        min_length=1,
        max_length=EngineLimits.max_spheres,
        description=f"1..max_spheres ({EngineLimits.max_spheres:,} by default) spheres",
    )
    voxel_size: EsdfVoxelSize | None = Field(default=None, description="the field's voxel size (m)")
    threshold: Threshold | None = Field(default=None, description="alpha at or above which a voxel is occupied")
    max_distance: MaxDistance | None = Field(default=None, description="the field's cap (m); radii must lie below")
    unknown_as: UnknownAs | None = Field(default=None, description="what voxels seen by no view count as")


class OutputsSpec(ApiModel):
    """What to compute from the encoded views. Everything is optional; an empty object asks only for the echo."""

    voxels: VoxelsSpec | None = Field(default=None, description="a voxel grid")
    depth: list[DepthSpec] = Field(
        default=[], fail_fast=True, max_length=MAX_DEPTH_CAMERAS, description="depth maps, one per camera"
    )
    points: Points | None = Field(
        default=None,
        description="points (N x 3, the request's frame) to query alpha at: a nested list or the array form with "
        "shape [N, 3]",
    )
    mesh: bool = Field(
        default=False,
        description="marching-cubes mesh of alpha = 0.5 at 1 cm, binary PLY, vertices in the request's frame; faces "
        "wound counter-clockwise seen from outside (normals point out of the occupied space)",
    )
    esdf: EsdfSpec | None = Field(default=None, description="a signed distance field and point queries on it")
    collision: CollisionSpec | None = Field(default=None, description="sphere clearances against a distance field")


class FrameSpec(ApiModel):
    frame_id: str = Field(
        default="world",
        min_length=1,
        max_length=100,
        description="frame of every pose, point and answer: the model's frame (GET /model), or the caller's own "
        "(e.g. base_link) when T_frame_workspace is given",
    )
    T_frame_workspace: Matrix4 | None = Field(
        default=None,
        description="4x4 row-major rigid pose of the model's workspace (world) frame in the frame `frame_id`: "
        "p_frame = T_frame_workspace @ p_workspace. Camera poses, points and sphere centres then come in frame_id "
        "and every answer goes back in it; voxel and ESDF boxes (bounds_min, bounds_max) stay in the workspace "
        "frame, where grids are axis-aligned (each answer grid carries T_frame_grid)",
    )

    @field_validator("frame_id")
    @classmethod
    def _frame_name(cls, frame_id: str) -> str:
        if not all("!" <= c <= "~" for c in frame_id):
            raise ValueError("must be printable ASCII without spaces or control characters (a frame name: base_link)")
        return frame_id


class PoseRefinementSpec(ApiModel):
    """Refine the source poses from the images before encoding: SIFT matches between the views and each view's
    rigid correction under a Gaussian prior of the calibration error. For poses known to a few mm and tenths of a
    degree (kinematics, hand-eye calibration); it needs 2 or more views with texture in common, and costs about
    0.2 s for 3 views and 0.7 s for 8 on 2 CPU cores (0.3 and 1.1 s with a table_plane). Each camera echo reports
    the correction."""

    position_sigma_m: FiniteFloat = Field(
        default=DEFAULT_POSE_SIGMA_M,
        ge=MIN_POSE_SIGMA_M,
        le=MAX_POSE_SIGMA_M,
        description="RMS size of each source position's error (m)",
    )
    rotation_sigma_deg: FiniteFloat = Field(
        default=DEFAULT_POSE_SIGMA_DEG,
        ge=MIN_POSE_SIGMA_DEG,
        le=MAX_POSE_SIGMA_DEG,
        description="RMS angle of each source rotation's error (degrees)",
    )
    table_plane: list[Annotated[FiniteFloat, Field(ge=-1000.0, le=1000.0)]] | None = Field(
        default=None,
        fail_fast=True,
        min_length=4,
        max_length=4,
        description="the table top the views see, as the plane a x + b y + c z = d of the request's frame: [a, b, "
        "c, d], the normal (a, b, c) of any length >= 1e-6, d in metres times that length (the table z = 0.75 of "
        "base_link: [0, 0, 1, 0.75]). Matches on the table then fix each camera's height and tilt over it, not "
        "only the views' relative poses; null: no plane",
    )


class SourcesSpec(FrameSpec):
    pose_refinement: PoseRefinementSpec | None = Field(
        default=None,
        description="omitted or null: the source poses are used as given; an object (may be {}): refined from "
        "the images first",
    )


class OccupancyRequestBase(SourcesSpec):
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
    views: list[View] = Field(
        fail_fast=True,
        min_length=MIN_VIEWS,
        max_length=MAX_VIEWS,
        description=f"{MIN_VIEWS}..{MAX_VIEWS} posed source images",
    )


class OccupancyMultipartRequest(OccupancyRequestBase):
    """The `request` part of a multipart/form-data POST /occupancy: views without `image`; the image of view i is
    the file part `image_<i>`."""

    views: list[ViewSpec] = Field(
        fail_fast=True,
        min_length=MIN_VIEWS,
        max_length=MAX_VIEWS,
        description=f"{MIN_VIEWS}..{MAX_VIEWS} views, without images",
    )


class SceneRequest(SourcesSpec):
    """POST /scenes as application/json: the views of /occupancy, without `outputs` (ask them of
    POST /scenes/{scene_id}/query; an `outputs` field is refused, 422)."""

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
                }
            ]
        }
    )
    views: list[View] = Field(
        fail_fast=True,
        min_length=MIN_VIEWS,
        max_length=MAX_VIEWS,
        description=f"{MIN_VIEWS}..{MAX_VIEWS} posed source images",
    )


class SceneMultipartRequest(SourcesSpec):
    """The `request` part of a multipart/form-data POST /scenes: views without `image`; the image of view i is the
    file part `image_<i>`."""

    views: list[ViewSpec] = Field(
        fail_fast=True,
        min_length=MIN_VIEWS,
        max_length=MAX_VIEWS,
        description=f"{MIN_VIEWS}..{MAX_VIEWS} views, without images",
    )


class SceneQueryRequest(ApiModel):
    """POST /scenes/{scene_id}/query: outputs computed on the cached scene, in the scene's frame."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {"outputs": {"collision": {"spheres": [{"center": [0.0, 0.0, 0.05], "radius": 0.02}]}}},
                {"outputs": {"esdf": {"encoding": [], "points": [[0.0, 0.0, 0.05], [0.1, 0.2, 0.1]]}}},
            ]
        }
    )
    outputs: OutputsSpec = Field(description="what to compute, as in POST /occupancy")


# ---------------------------------------------------------------- responses


class Array(BaseModel):
    """An n-d array: `data` is the base64 of the little-endian, C-order bytes of `dtype` with `shape`."""

    dtype: Literal[DTYPES]
    shape: list[int]
    data: str


class GridGeometry(BaseModel):
    """Voxel centres lie at origin + (index + 0.5) * voxel_size in the workspace frame, and at
    T_frame_grid @ ((index + 0.5) * voxel_size) in the response's frame; arrays are C-order over (x, y, z)."""

    origin: list[float] = Field(description="min corner of voxel [0, 0, 0] (m), in the workspace frame")
    T_frame_grid: list[list[float]] = Field(
        description="4x4 pose of the grid (origin at the min corner of voxel [0, 0, 0], axes along the workspace "
        "frame's, in which the grid is axis-aligned) in the response's frame_id; without T_frame_workspace a "
        "translation by origin"
    )
    voxel_size: float = Field(description="edge length (m)")
    shape: list[int] = Field(description="(nx, ny, nz)")
    axis_order: Literal["xyz"] = "xyz"


class PointField(BaseModel):
    """sensor_msgs/PointField."""

    name: str
    offset: int
    datatype: int = Field(description="7: FLOAT32")
    count: int


class PointCloud2Out(BaseModel):
    """The fields of a ROS sensor_msgs/PointCloud2 (header aside; its frame is the response's frame_id): one row of
    `width` points, each x, y, z (m) and alpha, float32 little endian."""

    height: int
    width: int
    fields: list[PointField]
    is_bigendian: bool
    point_step: int
    row_step: int
    is_dense: bool
    data: str | None = Field(default=None, description="base64 of the buffer (JSON answers; npz: its own entry)")


class OctomapOut(BaseModel):
    format: Literal["bt"] = "bt"
    resolution: float = Field(description="the leaves' edge length (m): the grid's voxel size")
    bytes: int
    data: str | None = Field(default=None, description="base64 of the .bt file (JSON answers; npz: its own entry)")


class VoxelsOut(BaseModel):
    grid: GridGeometry
    threshold: float
    state: Array | None = Field(default=None, description="uint8 (nx, ny, nz): 0 free, 1 occupied, 255 unknown")
    alpha: Array | None = Field(default=None, description="float16 (nx, ny, nz) occupancy probability")
    visibility: Array | None = Field(default=None, description="uint8 (nx, ny, nz): source views seeing the voxel")
    occupied_points: Array | None = Field(default=None, description="float32 (N, 3) centres of occupied voxels")
    occupied_points_pc2: PointCloud2Out | None = None
    octomap: OctomapOut | None = Field(default=None, description="the octomap_bt encoding")


class FieldSettings(BaseModel):
    """How a distance field was computed (echoed)."""

    voxel_size: float = Field(description="the field's voxel size (m), as in grid")
    grid: GridGeometry = Field(description="the field's grid")
    occupancy_grid: GridGeometry = Field(
        description="the grid the occupancy was evaluated and thresholded on: the field's box grown by max_distance "
        "within the workspace (the same grid when the box is the workspace)"
    )
    threshold: float
    max_distance: float
    unknown_as: Literal[UNKNOWN_POLICIES]


class EsdfPointsOut(BaseModel):
    distance: Array = Field(description="float32 (N,) signed distance (m); max_distance outside the box")
    gradient: Array = Field(description="float32 (N, 3) trilinear gradient; 0 outside the box")
    inside: Array = Field(description="bool (N,) whether each point lies in the field's box")


class EsdfOut(FieldSettings):
    distance: Array | None = Field(default=None, description="float32 (nx, ny, nz) signed distance (m)")
    gradient: Array | None = Field(default=None, description="float32 (nx, ny, nz, 3) unit direction of increase")
    points: EsdfPointsOut | None = None


class CollisionOut(FieldSettings):
    clearance: Array = Field(description="float32 (S,) distance at each centre minus its radius (m)")
    flag: Array = Field(description="bool (S,) clearance < 0: in collision")
    inside: Array = Field(description="bool (S,) whether each centre lies in the field's box (outside: free)")


class PoseRefinementEcho(BaseModel):
    """What refining a source pose did (request field pose_refinement)."""

    status: Literal["refined", "consistent", "too_few_matches", "rejected"] = Field(
        description="of the whole request: refined; consistent (the given poses fit the matches within 3x the "
        "refined ones' residual: kept as given); too_few_matches (no view had 30 matches: as given); rejected (the "
        "fit beyond 4 sigma of the prior, a failed fit: as given)"
    )
    refined: bool = Field(description="whether this view's pose moved (false: fewer than 30 matches, or as given)")
    matches: int = Field(description="inlier matches this view takes part in")
    T_given_refined: list[list[float]] = Field(
        description="4x4 rigid correction in the camera's own frame: T_world_cam (as used) = given @ this"
    )
    translation_m: float = Field(description="length of the correction's translation (m)")
    rotation_deg: float = Field(description="angle of the correction's rotation (degrees)")
    residual_px: float | None = Field(
        description="robust standard deviation of the request's matches off their epipolar lines after the fit "
        "(px at the model's image size); null without a fit"
    )
    given_residual_px: float | None = Field(description="the same under the given poses; null without a fit")


class CameraEcho(BaseModel):
    """How the service understood a camera, in the response's frame (`world` below is the response's frame_id)."""

    index: int
    name: str | None = None
    center_world: list[float] = Field(description="optical centre (x, y, z) in the response's frame (m)")
    T_world_cam: list[list[float]] = Field(
        description="the pose as used (4x4, camera -> the response's frame): the given one, or refined"
    )
    pose_given: Literal["T_world_cam", "T_cam_world"] = Field(description="which pose field the request used")
    used: bool = Field(
        description="whether the answer was built from this view: of more views than the model's scene_views (GET "
        "/model), the answer is built from the scene_views given views spread out the most around the workspace"
    )
    pose_refinement: PoseRefinementEcho | None = Field(
        default=None, description="present when the request asked for pose_refinement and the view was used"
    )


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
    data: str = Field(description="base64 of a binary PLY, vertices in the response's frame, metres")
    bytes: int


class ModelRef(BaseModel):
    name: str
    version: str


class OccupancyResponse(BaseModel):
    """Arrays come in the array form; with `Accept: application/x-npz` the same arrays come as one .npz file."""

    request_id: str
    frame_id: str = Field(description="the frame of every pose, point and direction of the answer")
    T_frame_workspace: list[list[float]] | None = Field(
        default=None, description="echoed when the request (or the scene) gave it"
    )
    model: ModelRef
    cameras: list[CameraEcho] = Field(description="the source views as understood")
    voxels: VoxelsOut | None = None
    depth: list[DepthOut] = []
    points: PointsOut | None = None
    mesh: MeshOut | None = None
    esdf: EsdfOut | None = None
    collision: CollisionOut | None = None
    timing_ms: dict[str, float] = Field(
        description="milliseconds per stage: decode, preprocess, pose_refinement (when asked), encoder, volume, "
        "voxels, visibility, depth, render_rgb, queries, mesh, esdf, collision, total"
    )


class SceneResponse(BaseModel):
    """A cached scene: query it at POST /scenes/{scene_id}/query on the same instance until expires_at."""

    scene_id: str = Field(description="32 hex digits")
    expires_at: str = Field(description="RFC 3339 UTC time after which the id is unknown (404)")
    ttl_s: float = Field(description="seconds from creation to expires_at (the server's scene_ttl_s)")
    memory_bytes: int = Field(
        description="bytes the cached volume and views hold (measured from the tensors); the grids later queries "
        "cache on the scene count against max_scene_memory_bytes too"
    )
    instance: str = Field(description="the instance holding the scene (also the X-Occupancy-Instance header)")
    frame_id: str = Field(description="the frame of the scene's queries and answers")
    T_frame_workspace: list[list[float]] | None = Field(default=None, description="echoed when given")
    model: ModelRef
    cameras: list[CameraEcho] = Field(description="the source views as understood")
    timing_ms: dict[str, float] = Field(
        description="milliseconds per stage: decode, preprocess, pose_refinement (when asked), encoder, volume, total"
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
    scene_views: int = Field(
        description="the most source views an answer is built from; a request may send up to limits.max_views, and "
        "of more than scene_views the answer is built from the ones spread out the most (cameras[].used)"
    )
    files: dict[str, dict[str, Any]] = Field(description="sha256 and size of each model file, verified at start")
    training: dict[str, Any] | None = None
    eval: dict[str, Any] | None = None
    accuracy: list[dict[str, Any]] = Field(
        default_factory=list,
        description="the figures recorded for this folder, one entry per evaluated dataset: the default rig's "
        "eval scenes as served, then the default rig and rig-family sets (rig_family_file; seed: of the simulated "
        "scenes, shared by a held-out set and its in-family twin) at 1 to 8 views, static cameras only and pose "
        "error; per setting the model's depth and occluded-surface MAE (m) and IoU, and StereoSGBM's depth MAE "
        "(m) on the same scenes (it reads the mid-pose eye pair in every setting)",
    )
    limits: dict[str, int | float] = Field(
        description="enforced limits (body bytes, views, pixels, voxels, points, ..., request_timeout_s)"
    )
    precision: str = Field(description="of the renderer MLP: bf16 or fp32")
    onnx_precision: str = Field(
        description="of the exported graphs in onnxruntime: fp32, or int8 (the model's int8 copy of the U-Net)"
    )
    threads: int
    manifest: dict[str, Any] = Field(description="the full manifest.json")
