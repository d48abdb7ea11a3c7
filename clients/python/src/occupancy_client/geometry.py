"""Pose helpers in numpy: Rodrigues, OpenCV extrinsics, and a sanity check of the poses the server echoes back.

Frames follow the project's conventions: the camera frame is OpenCV's optical frame (x right, y down, z forward),
``T_world_cam`` maps camera to world coordinates (``p_world = T_world_cam @ p_cam``), ``T_cam_world`` is its inverse
(`occupancy_client.protocol.invert_pose`).
"""

from __future__ import annotations

import numpy as np

from occupancy_client.protocol import invert_pose

OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])  # flips y and z: OpenGL camera (y up, z back) <-> optical frame


def rodrigues(rvec) -> np.ndarray:
    """Axis-angle vector (3,) (direction = axis, norm = angle in radians) -> rotation matrix (3, 3).

    Same result as ``cv2.Rodrigues(rvec)[0]``.
    """
    r = np.asarray(rvec, dtype=np.float64).reshape(-1)
    if r.shape != (3,):
        raise ValueError(f"rvec must hold 3 numbers, got shape {list(np.shape(rvec))}")
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.cos(theta) * np.eye(3) + np.sin(theta) * kx + (1.0 - np.cos(theta)) * np.outer(k, k)


def pose_from_opencv(rvec, tvec) -> np.ndarray:
    """OpenCV extrinsics (world -> camera: ``x_cam = R(rvec) @ x_world + tvec``, as from ``cv2.solvePnP`` or
    ``cv2.calibrateCamera``) -> ``T_cam_world`` (4, 4)."""
    t = np.asarray(tvec, dtype=np.float64).reshape(-1)
    if t.shape != (3,):
        raise ValueError(f"tvec must hold 3 numbers, got shape {list(np.shape(tvec))}")
    T = np.eye(4)
    T[:3, :3] = rodrigues(rvec)
    T[:3, 3] = t
    return T


def looks_at(T_world_cam, target, max_angle_deg: float = 60.0) -> bool:
    """Whether the camera's optical axis (+z) points within `max_angle_deg` of `target` (3,) (world)."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    to_target = np.asarray(target, dtype=np.float64) - T[:3, 3]
    dist = float(np.linalg.norm(to_target))
    if dist < 1e-9:
        return False
    cos = float(T[:3, 2] @ to_target) / dist
    return cos >= np.cos(np.deg2rad(max_angle_deg))


def _plausible(T_world_cam, center, bounds_min, max_distance: float) -> bool:
    T = np.asarray(T_world_cam, dtype=np.float64)
    c = T[:3, 3]
    return bool(np.linalg.norm(c - center) <= max_distance and c[2] >= bounds_min[2] and looks_at(T, center))


def level(T_world_cam, max_roll_deg: float = 20.0) -> bool:
    """Whether the camera is held the usual way up: the image's down axis (camera +y) points downwards in the
    world and the image's x axis is within `max_roll_deg` of horizontal."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    return bool(T[2, 1] < -0.2 and abs(T[2, 0]) <= np.sin(np.deg2rad(max_roll_deg)))


INVERTED = (
    "the pose looks inverted: T_cam_world (an 'extrinsic', e.g. from COLMAP, Open3D or cv2.solvePnP) was "
    "sent as T_world_cam; send it as T_cam_world instead"
)
OPENGL = (
    "the pose looks like it uses OpenGL camera axes (y up, z backwards, as nerfstudio/Blender); convert with "
    "T_world_cam @ diag(1, -1, -1, 1)"
)
BOTH = "the pose looks both inverted and in OpenGL camera axes"


def pose_warnings(
    poses_world_cam, camera_centers, bounds_min, bounds_max, max_distance: float = 1.5, names=None
) -> list[str]:
    """Check that cameras sit near the workspace, above the table, and look at it; diagnose the likely mix-up.

    :param poses_world_cam (V, 4, 4): the T_world_cam of each view as the server understood it.
    :param camera_centers (V, 3): the camera centres the server echoed (world frame).
    :param bounds_min, bounds_max (3,): the workspace box.
    A camera is wrong when its centre is more than `max_distance` m from the workspace centre, below the workspace
    floor (the table top), or when its optical axis points away from the workspace. The diagnosis tries the two
    classic mistakes, the inverted pose (``T_cam_world`` sent as ``T_world_cam``) and OpenGL camera axes (y up,
    z backwards: nerfstudio, Blender, three.js), and names the one that makes the camera plausible (level ones
    first, see `level`). The inverse of a camera looking down at a table can itself look at the table, but then
    its image is rolled by tens of degrees or upside down: such a rolled camera is reported too, though only when
    the inverted or flipped pose is a plausible, level camera (a camera really mounted rolled stays silent unless
    its inverse happens to be a plausible level camera).
    Returns one warning per suspicious view (empty: all fine).
    """
    lo, hi = np.asarray(bounds_min, float), np.asarray(bounds_max, float)
    center = 0.5 * (lo + hi)
    out = []
    for i, (T, c) in enumerate(zip(poses_world_cam, camera_centers, strict=True)):
        T = np.array(T, dtype=np.float64)
        c = np.asarray(c, dtype=np.float64)
        T[:3, 3] = c  # judge the centre the server actually used
        label = names[i] if names is not None else f"views[{i}]"
        dist = float(np.linalg.norm(c - center))
        problems = []
        if dist > max_distance:
            problems.append(f"its centre {np.round(c, 3).tolist()} is {dist:.2f} m from the workspace centre")
        if c[2] < lo[2]:
            problems.append(f"its centre is below the table (z = {c[2]:.3f} m)")
        if not looks_at(T, center):
            problems.append("it does not look at the workspace")
        candidates = [(invert_pose(T), INVERTED), (T @ OPENGL_TO_OPENCV, OPENGL)]
        if dist <= max_distance and c[2] >= lo[2]:
            candidates.reverse()  # a flip of the camera axes leaves the centre alone: try it first
        candidates.append((invert_pose(T) @ OPENGL_TO_OPENCV, BOTH))
        good = [why for cand, why in candidates if _plausible(cand, center, lo, max_distance) and level(cand)]
        if not problems:
            if level(T) or not good:
                continue
            roll = np.degrees(np.arctan2(T[2, 0], -T[2, 1]))
            problems.append(f"its image is rolled by {roll:+.0f} deg (the image's down axis is not the world's down)")
        fair = [why for cand, why in candidates if _plausible(cand, center, lo, max_distance)]
        cause = (
            good
            or fair
            or ["neither inverting it nor flipping OpenGL axes explains it; check the frame and units (metres)"]
        )[0]
        out.append(f"{label}: {'; '.join(problems)} - {cause}")
    return out
