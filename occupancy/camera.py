"""Pinhole cameras in the OpenCV optical frame (x right, y down, z forward), metres.

All camera and frame math of the project lives here: projection, back-projection, rays, resizing, pose validation,
the torch helpers the network uses to sample images at projected points, and the compiled count of the views that
see each point of a voxel lattice. The pose helpers the client needs too (`look_at`, `invert_pose`) are the
protocol's (`occupancy_client.protocol`).

Conventions (see CONVENTIONS.md): pixel (0, 0) is the centre of the top-left pixel, so u = fx * x / z + cx;
`T_world_cam` maps camera coordinates to world coordinates, `p_world = T_world_cam @ p_cam`.
Distortion follows OpenCV's order (k1, k2, p1, p2[, k3[, k4, k5, k6]]).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from occupancy.compiled import compiled, run_in_parts
from occupancy_client.protocol import invert_pose

ORTHONORMAL_TOL = 1e-4
MIN_DEPTH_M = 1e-6  # projections count as in front of a camera above this z-depth


class CameraError(ValueError):
    """An invalid camera description; `field` names the offending input (e.g. ``"T_world_cam"``)."""

    def __init__(self, field_name: str, problem: str):
        super().__init__(f"{field_name}: {problem}")
        self.field = field_name
        self.problem = problem


def validate_pose(T: np.ndarray, field_name: str = "T_world_cam") -> np.ndarray:
    """Check that `T` (4, 4) is a finite rigid transform with det R = +1 and bottom row [0, 0, 0, 1].

    Returns the pose as float64; raises `CameraError` naming `field_name` otherwise.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise CameraError(field_name, f"must be a 4x4 matrix, got shape {list(T.shape)}")
    if not np.all(np.isfinite(T)):
        raise CameraError(field_name, "contains non-finite values")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise CameraError(field_name, f"bottom row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    err = float(np.linalg.norm(R.T @ R - np.eye(3)))
    if err >= ORTHONORMAL_TOL:
        raise CameraError(field_name, f"rotation is not orthonormal (|R^T R - I| = {err:.3g})")
    if np.linalg.det(R) <= 0:
        raise CameraError(field_name, "rotation has det -1 (a reflection, not a rigid pose)")
    return T


def pose_error(rng: np.random.Generator, position_m: float, rotation_deg: float) -> np.ndarray:
    """A rigid error (4, 4): a rotation of exactly `rotation_deg` about a random axis and a translation of exactly
    `position_m` in a random direction (Rodrigues' formula)."""
    axis, direction = rng.normal(size=3), rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction /= np.linalg.norm(direction)
    angle = np.deg2rad(rotation_deg)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)
    T[:3, 3] = position_m * direction
    return T


def rotation_angle_deg(T: np.ndarray) -> float:
    """The angle (degrees) of the rotation of a rigid transform (4, 4) or of a rotation matrix (3, 3)."""
    R = np.asarray(T, dtype=np.float64)[:3, :3]
    return float(np.rad2deg(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


@dataclass(frozen=True)
class FrameTransform:
    """The caller's frame: `T_frame_workspace` (4, 4) rigid, the pose of the model's workspace (world) frame in the
    frame `frame_id` (e.g. base_link): p_frame = T_frame_workspace @ p_workspace. Requests give poses and points in
    `frame_id`; the service computes in the workspace frame and answers in `frame_id`. The identity (`identity`)
    is the model's own frame. Every conversion between the two is one of the methods below."""

    frame_id: str
    T_frame_workspace: np.ndarray = field(default_factory=lambda: np.eye(4))

    @classmethod
    def identity(cls, frame_id: str = "world") -> FrameTransform:
        return cls(frame_id, np.eye(4))

    @classmethod
    def from_request(cls, frame_id: str, T_frame_workspace, field_name: str = "T_frame_workspace") -> FrameTransform:
        """CameraError naming `field_name` unless the matrix is finite and rigid (`validate_pose`) and its
        translation within MAX_FRAME_OFFSET_M: float32 outputs in a frame 10 km away are 0.5 mm off."""
        T = validate_pose(np.asarray(T_frame_workspace, dtype=np.float64), field_name)
        offset = float(np.linalg.norm(T[:3, 3]))
        if offset > MAX_FRAME_OFFSET_M:
            raise CameraError(
                field_name,
                f"puts the workspace {offset:.6g} m from the frame's origin, over the limit of "
                f"{MAX_FRAME_OFFSET_M:g} m (points are answered in float32); give poses in a frame nearer the robot",
            )
        return cls(frame_id, T)

    @property
    def is_identity(self) -> bool:
        return bool(np.array_equal(self.T_frame_workspace, np.eye(4)))

    @property
    def T_workspace_frame(self) -> np.ndarray:
        return invert_pose(self.T_frame_workspace)

    @property
    def rotation(self) -> np.ndarray:
        """R (3, 3) of T_frame_workspace: vectors v_frame = R @ v_workspace."""
        return self.T_frame_workspace[:3, :3]

    def pose_in(self, T_frame_cam) -> np.ndarray:
        """A camera pose given in the caller's frame (camera -> frame) as T_workspace_cam."""
        if self.is_identity:
            return np.asarray(T_frame_cam, dtype=np.float64)
        return self.T_workspace_frame @ np.asarray(T_frame_cam, dtype=np.float64)

    def inverse_pose_in(self, T_cam_frame) -> np.ndarray:
        """An inverse pose given in the caller's frame (frame -> camera) as T_cam_workspace."""
        if self.is_identity:
            return np.asarray(T_cam_frame, dtype=np.float64)
        return np.asarray(T_cam_frame, dtype=np.float64) @ self.T_frame_workspace

    def pose_out(self, T_workspace_x: np.ndarray) -> np.ndarray:
        """A pose in the workspace frame (x -> workspace) as T_frame_x."""
        return T_workspace_x if self.is_identity else self.T_frame_workspace @ T_workspace_x

    def points_in(self, points_frame: np.ndarray) -> np.ndarray:
        """(N, 3) points in the caller's frame -> the workspace frame (float64)."""
        p = np.asarray(points_frame, dtype=np.float64)
        if self.is_identity:
            return p
        T = self.T_workspace_frame
        return p @ T[:3, :3].T + T[:3, 3]

    def plane_in(self, plane_frame, field_name: str = "plane") -> tuple[float, float, float, float]:
        """A plane a x + b y + c z = d given in the caller's frame as (a, b, c, d), (a, b, c) any normal of length
        >= 1e-6 -> (n_x, n_y, n_z, d) in the workspace frame with n unit; CameraError naming `field_name` for a
        shorter normal or a non-finite number."""
        plane = np.asarray(plane_frame, dtype=np.float64).reshape(-1)
        if plane.shape != (4,) or not np.all(np.isfinite(plane)):
            raise CameraError(field_name, f"must be 4 finite numbers [a, b, c, d], got {plane.tolist()}")
        length = float(np.linalg.norm(plane[:3]))
        if not length >= 1e-6:
            raise CameraError(field_name, f"the normal [a, b, c] must have a length >= 1e-6, got {plane[:3].tolist()}")
        n_frame, d_frame = plane[:3] / length, plane[3] / length
        n = self.rotation.T @ n_frame  # n_frame . (R p + t) = d_frame
        return (*n.tolist(), float(d_frame - n_frame @ self.T_frame_workspace[:3, 3]))

    def points_out(self, points_workspace: np.ndarray) -> np.ndarray:
        """(..., 3) workspace points -> the caller's frame, in their own dtype."""
        p = np.asarray(points_workspace)
        if self.is_identity:
            return p
        T = self.T_frame_workspace
        return (p.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(p.dtype)

    def vectors_out(self, vectors_workspace: np.ndarray) -> np.ndarray:
        """(..., 3) directions (e.g. distance gradients) rotated into the caller's frame, in their own dtype."""
        v = np.asarray(vectors_workspace)
        if self.is_identity:
            return v
        return (v.astype(np.float64) @ self.rotation.T).astype(v.dtype)

    def grid_pose(self, origin_workspace) -> np.ndarray:
        """T_frame_grid (4, 4): the pose of a grid axis-aligned in the workspace frame, its origin at the min corner
        of voxel [0, 0, 0], in the caller's frame; a voxel centre is T_frame_grid @ ((index + 0.5) * voxel_size)."""
        T = np.eye(4)
        T[:3, 3] = np.asarray(origin_workspace, dtype=np.float64)
        return self.pose_out(T)


# Physical limits of a camera description; the API documents each number (docs/api.md, "Limits").
MIN_FOV_DEG = 1.0  # horizontal and vertical field of view, 2 atan(size / 2f)
MAX_FOV_DEG = 179.0
PRINCIPAL_POINT_MARGIN = 2.0  # cx in [-m W, (1 + m) W], cy likewise: m image sizes beyond each edge
MAX_SKEW_RATIO = 1.0  # |s| <= fx
MAX_WINDOW_ZOOM = 4.0  # workspace_window: the smallest window is the image over this, per axis
MAX_RADIAL_COEFF = 100.0  # |k1|..|k6|
MAX_TANGENTIAL_COEFF = 1.0  # |p1|, |p2|
MAX_FRAME_OFFSET_M = 1e4  # |translation| of a request's T_frame_workspace


K_ROW_TOLERANCE = 1e-12  # K's last row may be [0, 0, 1] up to float rounding (then taken as exactly that), no more


def validate_intrinsics(K: np.ndarray, width: int, height: int, field_name: str = "K") -> np.ndarray:
    """Check K (3, 3) of a width x height image: finite, of the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]], and
    physically plausible: both fields of view in [MIN_FOV_DEG, MAX_FOV_DEG], the principal point within
    PRINCIPAL_POINT_MARGIN image sizes of the image, |s| <= MAX_SKEW_RATIO fx. Returns K as a float64 copy."""
    K = np.array(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise CameraError(field_name, f"must be a 3x3 matrix, got shape {list(K.shape)}")
    if not np.all(np.isfinite(K)):
        raise CameraError(field_name, "contains non-finite values")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CameraError(field_name, f"focal lengths must be > 0, got fx={K[0, 0]}, fy={K[1, 1]}")
    if np.any(np.abs(K[2] - [0.0, 0.0, 1.0]) > K_ROW_TOLERANCE) or K[1, 0] != 0:
        raise CameraError(field_name, "must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    K[2] = [0.0, 0.0, 1.0]
    if int(width) <= 0 or int(height) <= 0:
        raise CameraError("width" if int(width) <= 0 else "height", "must be a positive integer")
    for axis, (f, size, c) in enumerate(((K[0, 0], width, K[0, 2]), (K[1, 1], height, K[1, 2]))):
        name = "xy"[axis]
        fov = float(np.degrees(2.0 * np.arctan(0.5 * size / f)))
        if not MIN_FOV_DEG <= fov <= MAX_FOV_DEG:
            raise CameraError(
                field_name,
                f"f{name}={f:.6g} px gives a {fov:.3g} deg field of view over {size} px; it must lie in "
                f"[{MIN_FOV_DEG:g}, {MAX_FOV_DEG:g}] deg",
            )
        margin = PRINCIPAL_POINT_MARGIN * size
        if not -margin <= c <= size + margin:
            raise CameraError(
                field_name,
                f"principal point c{name}={c:.6g} px lies more than {PRINCIPAL_POINT_MARGIN:g} image sizes "
                f"({margin:g} px) outside the image",
            )
    if abs(K[0, 1]) > MAX_SKEW_RATIO * K[0, 0]:
        raise CameraError(field_name, f"skew s={K[0, 1]:.6g} exceeds fx={K[0, 0]:.6g}")
    return K


def validate_distortion(distortion, field_name: str = "distortion") -> np.ndarray | None:
    """OpenCV coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]) -> float64 (4|5|8,), or None when all are zero.

    Radial and rational terms are bounded by MAX_RADIAL_COEFF, tangential ones by MAX_TANGENTIAL_COEFF."""
    d = np.asarray(distortion, dtype=np.float64).reshape(-1)
    if d.size not in (4, 5, 8) or not np.all(np.isfinite(d)):
        raise CameraError(field_name, "must hold 4, 5 or 8 finite OpenCV coefficients")
    tangential = np.zeros(d.size, bool)
    tangential[2:4] = True
    if np.any(np.abs(d[tangential]) > MAX_TANGENTIAL_COEFF) or np.any(np.abs(d[~tangential]) > MAX_RADIAL_COEFF):
        raise CameraError(
            field_name,
            f"coefficients out of range: |k1..k6| <= {MAX_RADIAL_COEFF:g}, |p1|, |p2| <= {MAX_TANGENTIAL_COEFF:g}; "
            f"got {d.tolist()}",
        )
    return d if np.any(d) else None


def _coefficients(dist: np.ndarray) -> np.ndarray:
    k = np.zeros(8)
    k[: len(dist)] = dist
    return k


UNDISTORT_ITERATIONS = 30  # Newton steps at most, from the distorted point and in each homotopy stage
UNDISTORT_STAGES = 64  # homotopy stages from the optical axis, where Newton from the distorted point fails
UNDISTORT_TOLERANCE = 1e-10  # normalised units (1e-7 px at f = 1000 px)
UNFOLDED_CHECKS = 8  # points between the axis and a solution where the lens model must keep its orientation


@compiled
def _lens_model(x, y, k):  # pragma: no cover - compiled
    """OpenCV's model at (x, y) with coefficients k (8,): distorted (xd, yd), the Jacobian (jxx, jxy, jyy; it is
    symmetric) and the rational term's denominator. Where the denominator is 0 (the model's pole) every value
    but the denominator is NaN."""
    k1, k2, p1, p2, k3, k4, k5, k6 = k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7]
    r2 = x * x + y * y
    num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
    if den == 0.0:  # compiled division by zero raises
        return np.nan, np.nan, np.nan, np.nan, np.nan, den
    radial = num / den
    slope = ((k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)) * den - num * (k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2))) / (den * den)
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    jxx = radial + 2.0 * x * x * slope + 2.0 * p1 * y + 6.0 * p2 * x
    jxy = 2.0 * x * y * slope + 2.0 * p1 * x + 2.0 * p2 * y
    jyy = radial + 2.0 * y * y * slope + 6.0 * p1 * y + 2.0 * p2 * x
    return xd, yd, jxx, jxy, jyy, den


@compiled
def _newton(x, y, tx, ty, k, tolerance, iterations):  # pragma: no cover - compiled
    """Newton's method for model(x, y) = (tx, ty) from (x, y): (x, y, converged)."""
    for _ in range(iterations + 1):
        xd, yd, jxx, jxy, jyy, den = _lens_model(x, y, k)
        ex, ey = xd - tx, yd - ty
        if abs(ex) < tolerance and abs(ey) < tolerance:
            return x, y, True
        det = jxx * jyy - jxy * jxy
        if not (det != 0.0 and np.isfinite(det)):
            break
        x -= (jyy * ex - jxy * ey) / det
        y -= (jxx * ey - jxy * ex) / det
    return x, y, False


@compiled
def _unfolded(x, y, k, checks):  # pragma: no cover - compiled
    """Whether the model keeps its orientation (Jacobian determinant and denominator > 0) at `checks` points of
    the segment from the optical axis to (x, y), its end included."""
    for i in range(1, checks + 1):
        s = i / checks
        _, _, jxx, jxy, jyy, den = _lens_model(s * x, s * y, k)
        if not (jxx * jyy - jxy * jxy > 0.0 and den > 0.0):
            return False
    return True


@compiled
def _undistort_newton(xy_d, k, tolerance, iterations, stages, checks, xy):  # pragma: no cover - compiled
    """xy (N, 2) <- the undistorted coordinates of xy_d (N, 2) under OpenCV's model with coefficients k (8,) on
    the model's unfolded part around the optical axis: Newton from xy_d, and where that fails or lands past a fold,
    a homotopy from the axis (the target moved out in `stages` steps, Newton at each); NaN where neither finds one."""
    for i in range(xy_d.shape[0]):
        tx, ty = xy_d[i, 0], xy_d[i, 1]
        x, y, ok = _newton(tx, ty, tx, ty, k, tolerance, iterations)
        ok = ok and _unfolded(x, y, k, checks)
        if not ok:
            x, y, ok = 0.0, 0.0, True
            for stage in range(1, stages + 1):
                s = stage / stages
                x, y, ok = _newton(x, y, s * tx, s * ty, k, tolerance, iterations)
                if not (ok and _unfolded(x, y, k, checks)):
                    ok = False
                    break
        xy[i, 0] = x if ok else np.nan
        xy[i, 1] = y if ok else np.nan


@compiled
def _distort_points(xy, k, xy_d):  # pragma: no cover - compiled; covered through Camera.project
    """xy_d (N, 2) <- OpenCV's model (`_lens_model`) at the normalised coordinates xy (N, 2)."""
    for i in range(xy.shape[0]):
        xy_d[i, 0], xy_d[i, 1], _, _, _, _ = _lens_model(xy[i, 0], xy[i, 1], k)


def _distort_normalized(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Apply OpenCV's radial-tangential model to normalised coordinates (N, 2)."""
    xy = np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 2)
    xy_d = np.empty_like(xy)
    _distort_points(xy, _coefficients(dist), xy_d)
    return xy_d


@compiled
def _remap_tables(rows, K, k, width, height, steps, bits, whole, fraction):  # pragma: no cover - compiled
    """For each pixel of the image rows `rows` of an undistorted camera with intrinsics K (3, 3) (skew
    included), where the lens model with coefficients k (8,) puts its ray in the distorted image, as cv2.remap's
    fixed-point map: whole (H, W, 2) int16 <- the pixel in `steps` (2**bits) steps, rounded to even as cv2 rounds,
    shifted down by `bits`; fraction (H, W) uint16 <- its table index (v steps * `steps` + u steps). Points beyond
    the image (or NaN, at a rational model's pole) land two pixels outside it, where cv2 reads its zero border."""
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    for v in rows:
        y = (v - cy) / fy
        for u in range(width):
            xd, yd, _, _, _, _ = _lens_model((u - cx - s * y) / fx, y, k)
            ud, vd = fx * xd + s * yd + cx, fy * yd + cy
            ud = ud if ud > -2.0 else -2.0  # also NaN
            ud = ud if ud < width + 1.0 else width + 1.0
            vd = vd if vd > -2.0 else -2.0
            vd = vd if vd < height + 1.0 else height + 1.0
            iu, iv = int(np.rint(ud * steps)), int(np.rint(vd * steps))
            whole[v, u, 0], whole[v, u, 1] = iu >> bits, iv >> bits
            fraction[v, u] = (iv & (steps - 1)) * steps + (iu & (steps - 1))


def _undistort_normalized(xy_d: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Invert `_distort_normalized` (N, 2) (`_undistort_newton`); NaN where there is no preimage within
    UNDISTORT_TOLERANCE on the model's unfolded part around the optical axis."""
    xy_d = np.ascontiguousarray(xy_d, dtype=np.float64)
    xy = np.empty_like(xy_d)
    _undistort_newton(
        xy_d, _coefficients(dist), UNDISTORT_TOLERANCE, UNDISTORT_ITERATIONS, UNDISTORT_STAGES, UNFOLDED_CHECKS, xy
    )
    return xy


def compile_undistort() -> None:
    """Compile `_undistort_newton`, `_distort_points` and `_remap_tables` (about 1.5 s, once per process, less with
    numba's cache) on one point and one pixel, so that a server's first camera with a lens model does not pay for
    it."""
    _distort_normalized(_undistort_normalized(np.zeros((1, 2)), np.array([0.1, 0.0, 0.0, 0.0])), np.zeros(4))
    Camera(np.eye(3), 1, 1, np.eye(4), np.array([0.1, 0.0, 0.0, 0.0])).undistort_image(np.zeros((1, 1, 3), np.uint8))


DISTORTION_CHECK_PIXELS = 33  # per image side: the pixels where a camera's lens model must invert


@dataclass(frozen=True)
class Camera:
    """A posed pinhole camera.

    K: (3, 3) intrinsics in pixels; width, height: image size in pixels;
    T_world_cam: (4, 4) pose of the optical frame in the world frame;
    distortion: None or (4|5|8,) OpenCV coefficients.
    """

    K: np.ndarray
    width: int
    height: int
    T_world_cam: np.ndarray
    distortion: np.ndarray | None = None
    name: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", validate_intrinsics(self.K, self.width, self.height))
        object.__setattr__(self, "T_world_cam", validate_pose(self.T_world_cam))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        if self.distortion is not None:
            object.__setattr__(self, "distortion", validate_distortion(self.distortion))
            if self.distortion is not None:  # all-zero coefficients are None by now
                self._check_distortion_inverts()

    def _check_distortion_inverts(self) -> None:
        """CameraError naming distortion unless `pixels_to_normalized` inverts the lens model at a
        DISTORTION_CHECK_PIXELS^2 lattice of pixels over the whole image, corners included: a model that folds
        inside the image (a polynomial fitted to a smaller field of view) has pixels with no ray."""
        side = DISTORTION_CHECK_PIXELS
        u, v = np.meshgrid(np.linspace(-0.5, self.width - 0.5, side), np.linspace(-0.5, self.height - 0.5, side))
        uv = np.stack([u.ravel(), v.ravel()], axis=1)
        bad = np.flatnonzero(~np.all(np.isfinite(self.pixels_to_normalized(uv)), axis=1))
        if len(bad):
            raise CameraError(
                "distortion",
                f"the lens model does not invert over the image: pixel ({uv[bad[0], 0]:.1f}, {uv[bad[0], 1]:.1f}) "
                f"and {len(bad) - 1} more of {len(uv)} checked have no ray (the model folds back inside the image)",
            )

    @classmethod
    def from_T_cam_world(cls, K, width, height, T_cam_world, distortion=None, name="") -> Camera:
        """Build from the inverse pose (COLMAP/Open3D "extrinsic")."""
        T_cam_world = validate_pose(T_cam_world, "T_cam_world")
        return cls(K, width, height, invert_pose(T_cam_world), distortion, name)

    @property
    def T_cam_world(self) -> np.ndarray:
        return invert_pose(self.T_world_cam)

    @property
    def center_world(self) -> np.ndarray:
        """Optical centre (3,) in the world frame, metres."""
        return self.T_world_cam[:3, 3].copy()

    @property
    def projection_matrix(self) -> np.ndarray:
        """P = K [R | t] (3, 4), mapping homogeneous world points to homogeneous pixels (no distortion)."""
        return self.K @ self.T_cam_world[:3]

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixels uv (N, 2) and z-depth (N,) in metres, distortion applied.

        Points with z <= 0 get NaN pixels.
        """
        points_world = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        T = self.T_cam_world
        p_cam = points_world @ T[:3, :3].T + T[:3, 3]
        z = p_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p_cam[:, :2] / z[:, None]
        if self.distortion is not None:
            xy = _distort_normalized(xy, self.distortion)
        uv = xy @ self.K[:2, :2].T + self.K[:2, 2]
        uv[z <= 0] = np.nan
        return uv, z

    def pixels_to_normalized(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) -> undistorted normalised image coordinates (N, 2) (x/z, y/z)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        fx, fy, cx, cy, s = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2], self.K[0, 1]
        y = (uv[:, 1] - cy) / fy
        x = (uv[:, 0] - cx - s * y) / fx
        xy = np.stack([x, y], axis=1)
        if self.distortion is not None:
            xy = _undistort_normalized(xy, self.distortion)
        return xy

    def backproject(self, uv: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) with z-depth (N,) metres -> world points (N, 3)."""
        xy = self.pixels_to_normalized(uv)
        z = np.asarray(depth_m, dtype=np.float64).reshape(-1)
        p_cam = np.concatenate([xy * z[:, None], z[:, None]], axis=1)
        return p_cam @ self.T_world_cam[:3, :3].T + self.T_world_cam[:3, 3]

    def sample_nearest(self, image: np.ndarray, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Values of `image` (H, W) at the nearest pixel of each projected world point (N, 3).

        Returns values (N,) float (NaN where not in the image), z-depth (N,) of the points, and in_image (N,) bool
        (in front of the camera and inside [-0.5, W - 0.5] x [-0.5, H - 0.5]).
        """
        uv, z = self.project(points_world)
        with np.errstate(invalid="ignore"):
            inside = (
                np.isfinite(uv).all(1)
                & (z > 0)
                & (uv[:, 0] >= -0.5)
                & (uv[:, 0] <= self.width - 0.5)
                & (uv[:, 1] >= -0.5)
                & (uv[:, 1] <= self.height - 0.5)
            )
        ui = np.clip(np.round(np.nan_to_num(uv[:, 0])), 0, self.width - 1).astype(np.int64)
        vi = np.clip(np.round(np.nan_to_num(uv[:, 1])), 0, self.height - 1).astype(np.int64)
        values = np.where(inside, image[vi, ui], np.nan)
        return values, z, inside

    def pixel_grid(self) -> np.ndarray:
        """Centres of all pixels (H*W, 2), row-major (v outer, u inner)."""
        grid = np.empty((self.height, self.width, 2))
        grid[..., 0] = np.arange(self.width)
        grid[..., 1] = np.arange(self.height)[:, None]
        return grid.reshape(-1, 2)

    def rays(self, uv: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rays through pixels uv (N, 2) (default: all pixels, row-major).

        Returns origins (N, 3) world, unit directions (N, 3) world, and z_scale (N,): the z-depth of the point
        at distance t along the ray is t * z_scale.
        """
        uv = self.pixel_grid() if uv is None else uv
        x, y = np.ascontiguousarray(self.pixels_to_normalized(uv).T)
        inv_norm = 1.0 / np.sqrt(x * x + y * y + 1.0)
        R = self.T_world_cam[:3, :3]
        dirs = np.empty((len(x), 3))
        for axis in range(3):  # R (x, y, 1) / norm, row by row: no (N, 3) temporaries
            dirs[:, axis] = (R[axis, 0] * x + R[axis, 1] * y + R[axis, 2]) * inv_norm
        origins = np.empty_like(dirs)
        origins[:] = self.center_world
        return origins, dirs, inv_norm

    def resized(self, width: int, height: int) -> Camera:
        """The same camera for an image resized to (width, height), half-pixel rule: cx' = (cx + .5) W'/W - .5."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return Camera(K, width, height, self.T_world_cam, self.distortion, self.name)

    def cropped(self, x0: int, y0: int, width: int, height: int) -> Camera:
        """The same camera for the window of its image from pixel (x0, y0), width x height px (integers): the
        principal point moves by (-x0, -y0). Only for cameras without distortion."""
        if self.distortion is not None:
            raise CameraError("distortion", "cropping is only defined for undistorted cameras")
        K = self.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        return Camera(K, width, height, self.T_world_cam, None, self.name)

    def perturbed(self, T_cam_cam_err: np.ndarray) -> Camera:
        """The same camera with its pose off by a rigid error in its own frame (4, 4): T_world_cam @ T_cam_cam_err,
        as a calibration error moves a camera's believed pose while its image stays the same."""
        return Camera(
            self.K, self.width, self.height, self.T_world_cam @ validate_pose(T_cam_cam_err), self.distortion, self.name
        )

    def moved(self, T_new_world: np.ndarray) -> Camera:
        """The same camera in another world frame: T_new_world (4, 4) rigid maps world points to the new frame."""
        return Camera(
            self.K,
            self.width,
            self.height,
            validate_pose(T_new_world, "T_new_world") @ self.T_world_cam,
            self.distortion,
            self.name,
        )

    def mirrored_y(self) -> Camera:
        """The camera of the world mirrored in its y = 0 plane, seeing its image flipped left-right (u' = W - 1 - u).

        Mirroring the world is improper; flipping the image (x_cam -> -x_cam) makes the pose rigid again:
        T' = S T_world_cam F with S = diag(1, -1, 1), F = diag(-1, 1, 1). Only for cameras without distortion.
        """
        if self.distortion is not None:
            raise CameraError("distortion", "mirroring is only defined for undistorted cameras")
        K = self.K.copy()
        K[0, 1] = -K[0, 1]
        K[0, 2] = self.width - 1 - K[0, 2]
        S, F = np.diag([1.0, -1.0, 1.0, 1.0]), np.diag([-1.0, 1.0, 1.0, 1.0])
        return Camera(K, self.width, self.height, S @ self.T_world_cam @ F, None, self.name)

    def undistorted(self) -> Camera:
        """The camera after `undistort_image`: same K and pose, no distortion."""
        return Camera(self.K, self.width, self.height, self.T_world_cam, None, self.name)

    def undistort_image(self, image: np.ndarray) -> np.ndarray:
        """Remove lens distortion from an image (H, W[, C]) keeping K: each pixel of the result is the image
        sampled bilinearly (cv2.remap, 1/32-pixel steps, zero outside) where this camera's lens model (`project`'s:
        the skew applied after the distortion) puts the pixel's ray. Without skew this is cv2.undistort with K as
        the new camera matrix; cv2's map leaves a skew's term out of the distorted pixel."""
        import cv2

        if self.distortion is None:
            return image
        whole = np.empty((self.height, self.width, 2), np.int16)
        fraction = np.empty((self.height, self.width), np.uint16)
        run_in_parts(
            _remap_tables,
            np.arange(self.height),
            self.K,
            _coefficients(self.distortion),
            self.width,
            self.height,
            cv2.INTER_TAB_SIZE,
            cv2.INTER_BITS,
            whole,
            fraction,
            min_part=16,
        )
        return cv2.remap(image, whole, fraction, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def to_dict(self) -> dict:
        out = {
            "name": self.name,
            "K": self.K.tolist(),
            "width": self.width,
            "height": self.height,
            "T_world_cam": self.T_world_cam.tolist(),
        }
        if self.distortion is not None:
            out["distortion"] = self.distortion.tolist()
        return out


def box_corners(bounds_min, bounds_max) -> np.ndarray:
    """The 8 corners (8, 3) float64 (m) of the axis-aligned box [bounds_min, bounds_max] (3,) each."""
    return np.array([[x, y, z] for x in (bounds_min[0], bounds_max[0]) for y in (bounds_min[1], bounds_max[1])
                     for z in (bounds_min[2], bounds_max[2])], dtype=np.float64)  # fmt: skip


def workspace_window(
    camera: Camera, bounds_min, bounds_max, aspect: float, max_zoom: float = MAX_WINDOW_ZOOM
) -> tuple[int, int, int, int] | None:
    """The pixel window (x0, y0, width, height) of an undistorted camera's image that holds the image of the box
    [bounds_min, bounds_max] (m, world; its part inside the image), widened towards `aspect` (width / height) as
    far as the image allows and to at most `max_zoom` times smaller than the image. None where that window is the
    whole image, where part of the box lies behind the camera (its image is unbounded) or where none of it is in
    the image."""
    if camera.distortion is not None:
        raise CameraError("distortion", "the workspace window is only defined for undistorted cameras")
    uv, z = camera.project(box_corners(bounds_min, bounds_max))
    if np.any(z <= MIN_DEPTH_M):
        return None
    size = np.array([camera.width, camera.height], dtype=np.float64)
    lo, hi = np.floor(np.clip(uv.min(0), 0, size)), np.ceil(np.clip(uv.max(0), 0, size))
    if np.any(hi <= lo):
        return None
    w, h = hi - lo + 2  # a pixel of slack each side for the rounding below
    w, h = max(w, h * aspect), max(h, w / aspect)
    w = int(min(max(w, size[0] / max_zoom), size[0]))
    h = int(min(max(h, size[1] / max_zoom), size[1]))
    if (w, h) == (camera.width, camera.height):
        return None
    x0 = int(np.clip(np.floor((lo[0] + hi[0] - w) / 2), 0, camera.width - w))
    y0 = int(np.clip(np.floor((lo[1] + hi[1] - h) / 2), 0, camera.height - h))
    return x0, y0, w, h


def most_spread_views(cameras: list[Camera], centre_world, count: int) -> list[int]:
    """Indices (ascending) of `count` of `cameras` spread out as far as they go around the point centre_world (3,)
    (m, world): farthest-point selection under the angle the two camera centres subtend at the point (parallax)
    plus the angle between their optical axes (coverage), both in radians, from the two cameras farthest apart;
    ties go to the lower index. All indices where count >= len(cameras)."""
    if count >= len(cameras):
        return list(range(len(cameras)))
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    towards = np.stack([c.center_world for c in cameras]) - np.asarray(centre_world, np.float64)
    towards /= np.maximum(np.linalg.norm(towards, axis=1, keepdims=True), 1e-12)
    axes = np.stack([c.T_world_cam[:3, 2] for c in cameras])
    distance = sum(np.arccos(np.clip(u @ u.T, -1.0, 1.0)) for u in (towards, axes))
    first, second = (int(i) for i in np.unravel_index(np.argmax(distance), distance.shape))
    chosen = sorted({first, second})[:count]
    nearest = distance[chosen].min(axis=0)
    while len(chosen) < count:
        nearest[chosen] = -1.0
        pick = int(np.argmax(nearest))
        chosen.append(pick)
        nearest = np.minimum(nearest, distance[pick])
    return sorted(chosen)


def intrinsics_from_fov(width: int, height: int, hfov_deg: float, cx: float, cy: float) -> np.ndarray:
    """K (3, 3) with square pixels and the given horizontal field of view."""
    f = 0.5 * width / np.tan(np.deg2rad(hfov_deg) / 2)
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


# ---- torch helpers used by the network (no distortion: images are undistorted before the model sees them) ----


def project_points_torch(points_world: torch.Tensor, projection: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points (N, 3) with P (V, 3, 4) -> pixels uv (V, N, 2) and z-depth (V, N), in the inputs' dtype.

    One multiply-add per column of P, not a matrix product: under bf16 autocast (training) a matmul or einsum would
    run in bf16, whose 8-bit mantissa puts pixels 0.5 px off on average (up to 3.6 px at the model's 384x216), while
    the exported graphs and the engine project in float32. Four (V, N, 3) terms, not a (V, N, 3, 4) product: 4x
    faster on the CPU.
    """
    p = projection[:, None, :, 3]
    for axis in range(3):
        p = p + projection[:, None, :, axis] * points_world[None, :, axis, None]
    z = p[..., 2]
    return p[..., :2] / z.clamp(min=MIN_DEPTH_M).unsqueeze(-1), z


@compiled
def _count_lattice_views(
    rows, x, y, z, projection, image_size, surface, surface_offset, surface_tol, out
):  # pragma: no cover - compiled; covered through lattice_view_count
    """out[i, j, k] += the views v whose image area holds lattice point (x[i], y[j], z[k]), in front of the camera,
    for i in `rows`; with a non-empty `surface`, only where the point's z-depth is at most
    surface[surface_offset[v] + row * W + col] + surface_tol at its nearest pixel. float32 throughout, summed in
    project_points_torch's order."""
    half, min_depth = np.float32(0.5), np.float32(MIN_DEPTH_M)
    for v in range(projection.shape[0]):
        p = projection[v]
        w, h = image_size[v, 0], image_size[v, 1]
        u_max, v_max = w - half, h - half
        for i in rows:
            a0 = p[0, 3] + p[0, 0] * x[i]
            a1 = p[1, 3] + p[1, 0] * x[i]
            a2 = p[2, 3] + p[2, 0] * x[i]
            for j in range(y.shape[0]):
                b0 = a0 + p[0, 1] * y[j]
                b1 = a1 + p[1, 1] * y[j]
                b2 = a2 + p[2, 1] * y[j]
                for k in range(z.shape[0]):
                    depth = b2 + p[2, 2] * z[k]
                    if not depth > min_depth:
                        continue
                    col = (b0 + p[0, 2] * z[k]) / depth
                    row = (b1 + p[1, 2] * z[k]) / depth
                    if not (col >= -half and col <= u_max and row >= -half and row <= v_max):
                        continue
                    if surface.shape[0]:
                        ci = min(max(int(np.rint(col)), 0), int(w) - 1)
                        ri = min(max(int(np.rint(row)), 0), int(h) - 1)
                        if not depth <= surface[surface_offset[v] + ri * int(w) + ci] + surface_tol:
                            continue
                    out[i, j, k] += 1


def lattice_view_count(
    axes_world: list[np.ndarray],
    projection: np.ndarray,
    image_size: np.ndarray,
    surface_depth: list[np.ndarray] | None = None,
    surface_tol: float = 0.0,
) -> np.ndarray:
    """For the lattice of points (x_i, y_j, z_k) of world axes (nx,), (ny,), (nz,): the number of the V views
    P (V, 3, 4), image_size (V, 2) as (W, H), whose image area holds the point, in front of the camera ->
    (nx, ny, nz) int32.

    The same float32 arithmetic, in the same order, as `in_image_mask` of `project_points_torch` at every point, in
    one compiled pass without (V, N) temporaries, its x rows split over the threads. With `surface_depth`, V z-depth
    maps (H_v, W_v) (inf where nothing), a view counts only where the point's z-depth is at most its nearest pixel's
    depth + surface_tol.
    """
    x, y, z = (np.ascontiguousarray(a, np.float32) for a in axes_world)
    out = np.zeros((len(x), len(y), len(z)), np.int32)
    sizes = np.ascontiguousarray(image_size, np.float32)
    if surface_depth is None:
        surface, offset = np.zeros(0, np.float32), np.zeros(len(sizes), np.int64)
    else:
        surface = np.concatenate([np.asarray(d, np.float32).ravel() for d in surface_depth])
        offset = np.cumsum([0] + [d.size for d in surface_depth[:-1]]).astype(np.int64)
    run_in_parts(
        _count_lattice_views,
        np.arange(len(x)),
        x,
        y,
        z,
        np.ascontiguousarray(projection, np.float32),
        sizes,
        surface,
        offset,
        np.float32(surface_tol),
        out,
        min_part=8,
    )
    return out


def pixels_to_grid_sample(uv: torch.Tensor, image_size: torch.Tensor) -> torch.Tensor:
    """Pixels uv (V, N, 2) -> grid_sample(align_corners=False) coordinates (2u + 1) / W - 1.

    image_size: (V, 2) as (width, height) in pixels of the image the pixels refer to.
    """
    wh = image_size.to(uv.dtype).unsqueeze(1)
    return (2.0 * uv + 1.0) / wh - 1.0


def in_image_mask(uv: torch.Tensor, z: torch.Tensor, image_size: torch.Tensor) -> torch.Tensor:
    """(V, N) bool: in front of the camera and inside the image area [-0.5, W - 0.5] x [-0.5, H - 0.5]."""
    wh = image_size.to(uv.dtype).unsqueeze(1)
    inside = (uv >= -0.5) & (uv <= wh - 0.5)
    return (z > MIN_DEPTH_M) & inside[..., 0] & inside[..., 1]
