"""The simulated rig: `rig.json` -> posed cameras for every head pose, plus the workspace grid.

All geometry goes through occupancy.camera (intrinsics_from_fov, Camera) and the protocol's look_at. Camera names are
``eye_left_{p:02d}``, ``eye_right_{p:02d}``, ``head_rgbd_{p:02d}`` for head pose p, and ``static_{i}``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from occupancy.camera import Camera, intrinsics_from_fov
from occupancy.data import SceneCamera
from occupancy.grid import WorkspaceGrid
from occupancy_client.protocol import look_at

DEFAULT_RIG = Path(__file__).with_name("rig.json")
HEAD_CAMERAS = ("eye_left", "eye_right", "head_rgbd")


def load_rig(path: Path | str | None = None) -> dict:
    """The rig description (see rig.json's "_doc" fields and docs/own_rig.md); `path` None -> the shipped rig.json.

    Validated (occupancy.sim.schema.validate_rig; RigError names the file, the key path and the problem) and
    returned as written."""
    from occupancy.sim.schema import read_json, validate_rig

    path = DEFAULT_RIG if path is None else Path(path)
    return validate_rig(read_json(path), path)


def workspace_grid(rig: dict) -> WorkspaceGrid:
    ws = rig["workspace"]
    return WorkspaceGrid(tuple(ws["bounds_min"]), tuple(ws["bounds_max"]), float(ws["voxel_size"]))


def rig_intrinsics(
    rig: dict, width: int, height: int, hfov_deg: float, principal_offset_px: list[float] | None = None
) -> np.ndarray:
    """K (3, 3) of a TinyRenderer camera: square pixels, principal point W/2 + cx_offset, H/2 + cy_offset, plus the
    camera's own `principal_offset_px` (dx, dy) when given (rendered with an off-axis frustum, see render.py)."""
    r = rig["render"]
    cx, cy = width / 2 + float(r["cx_offset_px"]), height / 2 + float(r["cy_offset_px"])
    if principal_offset_px is not None:
        cx, cy = cx + float(principal_offset_px[0]), cy + float(principal_offset_px[1])
    return intrinsics_from_fov(width, height, hfov_deg, cx, cy)


def principal_shift(rig: dict, camera: Camera) -> tuple[float, float]:
    """(dx, dy) px of the camera's principal point from TinyRenderer's natural one (W/2 + cx_offset, ...)."""
    r = rig["render"]
    return (
        float(camera.K[0, 2] - (camera.width / 2 + float(r["cx_offset_px"]))),
        float(camera.K[1, 2] - (camera.height / 2 + float(r["cy_offset_px"]))),
    )


def head_yaws_deg(rig: dict) -> np.ndarray:
    """(num_poses,) pan angles in degrees, index 0 looking right (-y), the last looking left (+y)."""
    h = rig["head"]
    return np.linspace(float(h["yaw_min_deg"]), float(h["yaw_max_deg"]), int(h["num_poses"]))


def head_pose(rig: dict, pose_index: int) -> np.ndarray:
    """`T_world_head` (4, 4) of the head's optical frame (x right, y down, z forward) at head pose `pose_index`."""
    h = rig["head"]
    yaw = np.deg2rad(head_yaws_deg(rig)[pose_index])
    tilt = np.deg2rad(float(h["tilt_deg"]))
    pivot = np.asarray(h["pivot"], dtype=np.float64)
    forward = np.array([np.cos(yaw) * np.cos(tilt), np.sin(yaw) * np.cos(tilt), -np.sin(tilt)])
    return look_at(pivot, pivot + forward)


def head_camera(rig: dict, kind: str, pose_index: int) -> SceneCamera:
    """One head-mounted camera (`kind` in HEAD_CAMERAS) at head pose `pose_index`."""
    spec = rig["head_cameras"][kind]
    T_head_cam = np.eye(4)
    T_head_cam[:3, 3] = spec["offset"]
    K = rig_intrinsics(rig, spec["width"], spec["height"], spec["hfov_deg"], spec.get("principal_offset_px"))
    cam = Camera(
        K, spec["width"], spec["height"], head_pose(rig, pose_index) @ T_head_cam, name=f"{kind}_{pose_index:02d}"
    )
    return SceneCamera(cam, spec["role"], pose_index)


def static_cameras(rig: dict) -> list[SceneCamera]:
    out = []
    for spec in rig["static_cameras"]["cameras"]:
        K = rig_intrinsics(rig, spec["width"], spec["height"], spec["hfov_deg"], spec.get("principal_offset_px"))
        T = look_at(np.asarray(spec["eye"], float), np.asarray(spec["target"], float))
        out.append(SceneCamera(Camera(K, spec["width"], spec["height"], T, name=spec["name"]), "static_rgbd", None))
    return out


def rig_cameras(rig: dict) -> list[SceneCamera]:
    """Every camera of the rig: per head pose eye_left, eye_right, head_rgbd; then the static cameras."""
    cams = [head_camera(rig, kind, p) for p in range(int(rig["head"]["num_poses"])) for kind in HEAD_CAMERAS]
    return cams + static_cameras(rig)


def frustum_coverage(camera: Camera, points_world: np.ndarray) -> np.ndarray:
    """(N,) bool: points that project inside the image of `camera`, in front of it (no occlusion test)."""
    uv, z = camera.project(points_world)
    with np.errstate(invalid="ignore"):
        inside = (uv[:, 0] >= -0.5) & (uv[:, 0] <= camera.width - 0.5)
        inside &= (uv[:, 1] >= -0.5) & (uv[:, 1] <= camera.height - 0.5)
    return inside & (z > 0)
