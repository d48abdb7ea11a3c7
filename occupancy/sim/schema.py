"""Schemas of the simulator's rig files (`rig.json`, `--rig`) and rig-family files (`rig_family.json`, `--rig-family`).

Both are typed, frozen pydantic models with `extra="forbid"`: a misspelt or unknown key, a missing key, a wrong type
or an out-of-range value raises `RigError`, whose message names the file, the key path (`head.tilt_deg`,
`static_cameras.cameras[1].eye`) and the problem. Keys starting with `_doc` are comments, allowed anywhere.
Values are strict: a number given as a string, or a float where an integer is wanted, is an error.

Validation only checks: `load_rig` / `load_family` return the JSON as written (the dict the simulator uses), so the
fixed rig's scenes stay byte-identical. docs/own_rig.md documents every key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from occupancy import config
from occupancy.config import ConfigError
from occupancy_client.protocol import MAX_CAMERA_DISTANCE_M

MAX_IMAGE_PX = 4096
SIGHT_SAMPLES = 9  # per axis: the points of the workspace box a rig camera must see one of
MAX_WORKSPACE_VOXELS = 16_000_000  # ground-truth voxels of a rig's workspace (the shipped rig's: 144,000)
HEAD_CAMERA_KINDS = ("eye_left", "eye_right", "head_rgbd")


RIG_COMMENTS = "; keys starting with _doc are comments"


class RigError(ConfigError):
    """A rig or rig-family file that cannot be used: `problems` is [(key path, problem)], the first is `key`."""

    def __init__(self, path: Path | str | None, problems: list[tuple[str, str]]):
        super().__init__("<rig>" if path is None else path, problems)


# ---------------------------------------------------------------- value types


def _ordered(v: list) -> list:
    if v[0] > v[1]:
        raise ValueError(f"must be [low, high] with low <= high, got {v}")
    return v


def _num(ge: float | None = None, le: float | None = None, gt: float | None = None, lt: float | None = None):
    return Annotated[float, Field(ge=ge, le=le, gt=gt, lt=lt, allow_inf_nan=False)]


def _vec(n: int, item=None):
    return Annotated[list[item or _num()], Field(min_length=n, max_length=n)]


def _range(ge: float | None = None, le: float | None = None, gt: float | None = None, integer: bool = False):
    item = Annotated[int, Field(ge=ge, le=le, gt=gt)] if integer else _num(ge=ge, le=le, gt=gt)
    return Annotated[list[item], Field(min_length=2, max_length=2), AfterValidator(_ordered)]


Vec2 = _vec(2)
Vec3 = _vec(3)
ImagePx = Annotated[int, Field(ge=8, le=MAX_IMAGE_PX)]
Hfov = _num(gt=1.0, lt=179.0)
PixelOffset = _vec(2, _num(ge=-64.0, le=64.0))
CameraName = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


def _above(lo_field: str):
    """A field validator: every component exceeds `lo_field`'s."""

    def check(cls, v, info: ValidationInfo):
        lo = info.data.get(lo_field)
        if lo is not None and any(h <= low for h, low in zip(v, lo, strict=False)):
            raise ValueError(f"must exceed {lo_field} {lo} on every axis, got {v}")
        return v

    return check


# ---------------------------------------------------------------- sections shared by rigs and families


class Workspace(_Model):
    bounds_min: Vec3
    bounds_max: Vec3
    voxel_size: _num(gt=0.0, le=0.1)
    check_bounds = field_validator("bounds_max")(_above("bounds_min"))

    @model_validator(mode="after")
    def _voxel_count(self) -> Workspace:
        sides = np.subtract(self.bounds_max, self.bounds_min)
        if np.any(sides < self.voxel_size):
            raise ValueError(
                f"every side of the box must hold a voxel of {self.voxel_size:g} m, got sides {sides.tolist()}"
            )
        counts = np.ceil(sides / self.voxel_size - 1e-9)
        total = float(np.prod(np.maximum(counts, 1.0)))
        if total > MAX_WORKSPACE_VOXELS:
            raise ValueError(
                f"the box holds {total:.3g} voxels of {self.voxel_size:g} m, over the limit of "
                f"{MAX_WORKSPACE_VOXELS:,} (every scene's ground-truth grid): a coarser voxel_size or a smaller box"
            )
        return self


class Table(_Model):
    top_min: Vec2
    top_max: Vec2
    thickness: _num(gt=0.0, le=1.0)
    texture_px: Annotated[int, Field(ge=8, le=4096)]
    floor_z: _num(lt=0.0, ge=-10.0)
    floor_half_size: _num(gt=0.0, le=100.0)
    floor_texture_px: Annotated[int, Field(ge=8, le=4096)]
    check_top = field_validator("top_max")(_above("top_min"))


class Render(_Model):
    near: _num(gt=0.0, le=1.0)
    far: _num(gt=0.0, le=100.0)
    cx_offset_px: _num(ge=-4.0, le=4.0)
    cy_offset_px: _num(ge=-4.0, le=4.0)

    @field_validator("far")
    @classmethod
    def _far(cls, v, info: ValidationInfo):
        if info.data.get("near") is not None and v <= info.data["near"]:
            raise ValueError(f"must exceed near ({info.data['near']}), got {v}")
        return v


class Lighting(_Model):
    elevation_deg: _range(ge=-90.0, le=90.0)
    azimuth_deg: _range(ge=-360.0, le=360.0)
    color: _range(ge=0.0, le=1.0)
    ambient: _range(ge=0.0, le=2.0)
    diffuse: _range(ge=0.0, le=2.0)
    specular: _range(ge=0.0, le=2.0)
    light_distance: _num(gt=0.0, le=100.0)


class _PhysicsBase(_Model):
    time_step: _num(gt=0.0, le=0.1)
    solver_iterations: Annotated[int, Field(ge=1, le=1000)]
    gravity: _num(ge=-100.0, le=0.0)
    drop_footprint_min: Vec2
    drop_footprint_max: Vec2
    drop_clearance: _num(ge=0.0, le=1.0)
    rest_linear: _num(gt=0.0)
    rest_angular: _num(gt=0.0)
    rest_steps: Annotated[int, Field(ge=1, le=100000)]
    max_steps: Annotated[int, Field(ge=1, le=100000)]
    out_tolerance: _num(ge=0.0, le=0.1)
    max_attempts: Annotated[int, Field(ge=1, le=1000)]
    check_footprint = field_validator("drop_footprint_max")(_above("drop_footprint_min"))


def _object_types(v: dict) -> dict:
    from occupancy.sim.objects import ALL_OBJECT_TYPES

    if not v:
        raise ValueError("must name at least one object type")
    unknown = sorted(set(v) - set(ALL_OBJECT_TYPES))
    if unknown:
        raise ValueError(f"unknown object type(s) {unknown}; known: {sorted(ALL_OBJECT_TYPES)}")
    return v


ObjectTypes = Annotated[dict[str, _num(gt=0.0)], AfterValidator(_object_types)]


# ---------------------------------------------------------------- the rig (rig.json, --rig, a family scene's rig.json)


class Physics(_PhysicsBase):
    objects_per_scene: Annotated[int, Field(ge=0, le=50)]

    @field_validator("objects_per_scene")
    @classmethod
    def _within_attempts(cls, v, info: ValidationInfo):
        attempts = info.data.get("max_attempts")
        if attempts is not None and v > attempts:
            raise ValueError(f"must be <= max_attempts ({attempts}): every object dropped takes one draw, got {v}")
        return v


class Head(_Model):
    pivot: Vec3
    tilt_deg: _num(ge=-90.0, le=90.0)
    yaw_min_deg: _num(ge=-180.0, le=180.0)
    yaw_max_deg: _num(ge=-180.0, le=180.0)
    num_poses: Annotated[int, Field(ge=1, le=100)]

    @field_validator("yaw_max_deg")
    @classmethod
    def _yaw(cls, v, info: ValidationInfo):
        if info.data.get("yaw_min_deg") is not None and v < info.data["yaw_min_deg"]:
            raise ValueError(f"must be >= yaw_min_deg ({info.data['yaw_min_deg']}), got {v}")
        return v


class HeadCamera(_Model):
    role: Literal["eye_left", "eye_right", "head_rgbd"]
    width: ImagePx
    height: ImagePx
    hfov_deg: Hfov
    offset: _vec(3, _num(ge=-1.0, le=1.0))
    principal_offset_px: PixelOffset | None = None


class HeadCameras(_Model):
    eye_left: HeadCamera
    eye_right: HeadCamera
    head_rgbd: HeadCamera

    @model_validator(mode="after")
    def _roles(self):
        for key in ("eye_left", "eye_right", "head_rgbd"):
            if getattr(self, key).role != key:
                raise ValueError(f"{key}.role must be {key!r} (its key), got {getattr(self, key).role!r}")
        return self


class StaticCamera(_Model):
    name: CameraName
    width: ImagePx
    height: ImagePx
    hfov_deg: Hfov
    eye: Vec3
    target: Vec3
    principal_offset_px: PixelOffset | None = None

    @field_validator("target")
    @classmethod
    def _target(cls, v, info: ValidationInfo):
        eye = info.data.get("eye")
        if eye is not None:
            d = np.subtract(v, eye)
            if np.linalg.norm(d) < 1e-3:
                raise ValueError(f"must differ from eye {eye}")
            if np.hypot(d[0], d[1]) < 1e-3 * np.linalg.norm(d):
                raise ValueError("the camera must not look straight up or down (its image x axis is horizontal)")
        return v


class StaticCameras(_Model):
    cameras: Annotated[list[StaticCamera], Field(max_length=32)]

    @field_validator("cameras")
    @classmethod
    def _names(cls, v):
        names = [c.name for c in v]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"camera names must be unique, repeated: {dup}")
        clash = [n for n in names if any(n.startswith(f"{k}_") for k in HEAD_CAMERA_KINDS)]
        if clash:
            raise ValueError(f"names {clash} clash with the head cameras' names (eye_left_00, ...)")
        return v


class Objects(_Model):
    """The object draw of a rig; a rig without this section draws the fixed rig's set (objects.OBJECT_TYPES)."""

    types: ObjectTypes
    scale: _range(gt=0.0, le=3.0)


class Rig(_Model):
    workspace: Workspace
    table: Table
    render: Render
    lighting: Lighting
    physics: Physics
    head: Head
    head_cameras: HeadCameras
    static_cameras: StaticCameras
    objects: Objects | None = None


# ---------------------------------------------------------------- the rig family (--rig-family)


class Lens(_Model):
    """A lens and sensor: width drawn in steps of `width_step_px`, an aspect ratio from `aspect_ratios` (height =
    width * h / w), horizontal FOV, and principal-point offsets (px) on top of TinyRenderer's centre."""

    width_px: _range(ge=8, le=MAX_IMAGE_PX, integer=True)
    width_step_px: Annotated[int, Field(ge=1, le=256)]
    aspect_ratios: Annotated[list[Annotated[str, Field(pattern=r"^[1-9][0-9]?:[1-9][0-9]?$")]], Field(min_length=1)]
    hfov_deg: _range(gt=1.0, le=179.0)
    principal_offset_px: _range(ge=-64.0, le=64.0)

    @field_validator("width_step_px")
    @classmethod
    def _step(cls, v, info: ValidationInfo):
        w = info.data.get("width_px")
        if w is not None and w[1] // v * v < w[0]:
            raise ValueError(f"no multiple of {v} lies in width_px {w}")
        return v

    @field_validator("aspect_ratios")
    @classmethod
    def _heights(cls, v, info: ValidationInfo):
        w = info.data.get("width_px")
        for ratio in v if w is not None else ():
            aw, ah = (int(x) for x in ratio.split(":"))
            if round(w[1] * ah / aw) > MAX_IMAGE_PX:
                raise ValueError(
                    f"{ratio!r} makes images up to {round(w[1] * ah / aw)} px high at width_px {w[1]}, over "
                    f"{MAX_IMAGE_PX}"
                )
        return v


class FamilyHead(_Model):
    pivot_x: _range()
    pivot_y: _range()
    pivot_z: _range()
    tilt_offset_deg: _range(ge=-60.0, le=60.0)
    pan_centre_offset_deg: _range(ge=-90.0, le=90.0)
    pan_half_range_deg: _range(ge=0.0, le=90.0)
    num_poses: _range(ge=1, le=99, integer=True)
    neck_length_m: _range(ge=0.0, le=0.5)
    neck_elevation_deg: _range(ge=-90.0, le=90.0)
    eye_baseline_m: _range(ge=0.0, le=0.5)
    rgbd_above_eyes_m: _range(ge=-0.2, le=0.2)
    eyes: Lens
    head_rgbd: Lens


class FamilyStatic(_Model):
    count: _range(ge=0, le=32, integer=True)
    distance_m: _range(gt=0.05, le=MAX_CAMERA_DISTANCE_M)
    elevation_deg: _range(ge=-85.0, le=85.0)
    azimuth_deg: _range(ge=-360.0, le=360.0)
    target_jitter_m: _num(ge=0.0, le=0.5)
    lens: Lens


class FamilyObjects(_Model):
    per_scene: _range(ge=0, le=50, integer=True)
    types: ObjectTypes
    scale: _range(gt=0.0, le=3.0)


class CalibrationError(_Model):
    """Per-view pose error of source views, applied by training/evaluation (not the simulator): magnitudes drawn
    uniformly from these ranges, in a random direction / about a random axis (occupancy.camera.pose_error)."""

    position_m: _range(ge=0.0, le=0.05)
    rotation_deg: _range(ge=0.0, le=5.0)


class Family(_Model):
    workspace: Workspace
    table: Table
    render: Render
    lighting: Lighting
    physics: _PhysicsBase
    head: FamilyHead
    static_cameras: FamilyStatic
    objects: FamilyObjects
    calibration_error: CalibrationError

    @field_validator("objects")
    @classmethod
    def _within_attempts(cls, v: FamilyObjects, info: ValidationInfo):
        physics = info.data.get("physics")
        if physics is not None and v.per_scene[1] > physics.max_attempts:
            raise ValueError(
                f"per_scene: its largest count {v.per_scene[1]} exceeds physics.max_attempts "
                f"({physics.max_attempts}); every object dropped takes one draw"
            )
        return v


# ---------------------------------------------------------------- validation with readable errors


def strip_docs(x):
    """`x` without the dict keys that start with `_doc` (comments), recursively."""
    if isinstance(x, dict):
        return {k: strip_docs(v) for k, v in x.items() if not (isinstance(k, str) and k.startswith("_doc"))}
    if isinstance(x, list):
        return [strip_docs(v) for v in x]
    return x


def validate(model: type[BaseModel], data, path: Path | str | None) -> BaseModel:
    """`model` from `data` (JSON, `_doc` keys allowed), or RigError naming `path`, key paths and problems."""
    try:
        return config.validate(model, strip_docs(data), "<rig>" if path is None else path, RIG_COMMENTS)
    except ConfigError as e:
        raise RigError(path, e.problems) from None


def read_json(path: Path | str) -> dict:
    try:
        return config.read_json(path)
    except ConfigError as e:
        raise RigError(path, e.problems) from None


def validate_rig(rig: dict, path: Path | str | None = None) -> dict:
    """Check a rig dict against the schema, then its cameras against the engine's physical limits (FOVs, principal
    points, camera centres within MAX_CAMERA_DISTANCE_M of the workspace box). Returns `rig` unchanged."""
    from occupancy.camera import CameraError
    from occupancy.sim.rig import head_camera, static_cameras

    validate(Rig, rig, path)
    ws = rig["workspace"]
    lo, hi = np.asarray(ws["bounds_min"], float), np.asarray(ws["bounds_max"], float)
    poses = sorted({0, int(rig["head"]["num_poses"]) // 2, int(rig["head"]["num_poses"]) - 1})
    checks = [(f"head_cameras.{k}", lambda k=k, p=p: head_camera(rig, k, p)) for k in HEAD_CAMERA_KINDS for p in poses]
    n_static = len(rig["static_cameras"]["cameras"])
    checks += [(f"static_cameras.cameras[{i}]", lambda i=i: static_cameras(rig)[i]) for i in range(n_static)]
    for key, make in checks:
        try:
            cam = make().camera
        except CameraError as e:
            raise RigError(path, [(key, f"not a usable camera: {e}")]) from None
        centre = cam.center_world
        where = "head.pivot" if key.startswith("head_cameras") else f"{key}.eye"
        distance = float(np.linalg.norm(centre - np.clip(centre, lo, hi)))
        if distance > MAX_CAMERA_DISTANCE_M:
            problem = f"camera centre lies {distance:.3g} m from the workspace box (max {MAX_CAMERA_DISTANCE_M:g})"
            raise RigError(path, [(where, problem)])
        problem = _sight_problem(cam, lo, hi, rig["render"])
        if problem:
            raise RigError(path, [(where if "table top" in problem else key, problem)])
    return rig


def _sight_problem(cam, lo: np.ndarray, hi: np.ndarray, render: dict) -> str | None:
    """Why a rig camera would render nothing of the workspace box [lo, hi] (its floor is the table top), or None:
    its centre at or below the table top, none of SIGHT_SAMPLES^3 points spread over the box in its image in front
    of it, or the box centre's depth outside the renderer's [near, far]."""
    if cam.center_world[2] <= lo[2]:
        return f"camera centre lies at z = {cam.center_world[2]:.3g} m, not above the table top (z = {lo[2]:g} m)"
    axes = [np.linspace(a, b, SIGHT_SAMPLES) for a, b in zip(lo, hi, strict=True)]
    points = np.vstack([np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3), (lo + hi) / 2])
    uv, z = cam.project(points)
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height)
    if not inside.any():
        return f"sees none of the workspace box (none of {len(points)} points spread over it in the image)"
    if not render["near"] < z[-1] < render["far"]:
        near, far = render["near"], render["far"]
        return f"the workspace centre lies {z[-1]:.3g} m deep, outside render near {near:g} .. far {far:g} m"
    return None


def validate_family(family: dict, path: Path | str | None = None) -> dict:
    """Check a rig-family dict against the schema. Returns `family` unchanged."""
    validate(Family, family, path)
    return family
