"""Fuzzing the live service: hypothesis strategies for valid-looking POST /occupancy requests, how to send them and
what their answers must be; and the schemathesis command line (every check, tests/schemathesis.toml).

Shared by tests/test_service_fuzz.py and tests/test_service_schemathesis.py (CI-sized) and scripts/fuzz_service.py
(long runs; it puts tests/ on sys.path), so no pytest here.

The requests get past image decoding: real PNG and JPEG images (baseline, progressive, RGBA, 16-bit, palette, with an
EXIF orientation tag; grey ones, which must be refused), intrinsics around a plausible field of view and at or just
past the documented limits (docs/api.md, "Cameras"), look-at poses around the workspace box (some slightly non-rigid
or far), voxel grids over sub-boxes, small depth cameras and query points, sent as JSON or multipart.

Every generated part is graded against the documented rules: `ok` (must be accepted), `edge` (within rounding of a
limit: either answer is right) or `bad` (must be refused). A case with a `bad` part must get 422 naming one of its
`bad` or `edge` fields, a case with only `ok` parts must get 200, and any case may get 503 with Retry-After. So the
fuzzing finds wrong statuses and misnamed fields as well as 5xx and hangs.
"""

from __future__ import annotations

import base64
import io
import json
import math
import re
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import httpx
import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st
from PIL import Image

SCHEMATHESIS_CONFIG = Path(__file__).resolve().parent / "schemathesis.toml"
OPENAPI = Path(__file__).resolve().parent.parent / "openapi" / "openapi.json"
SLACK_S = 2.0  # an answer later than the server's request_timeout_s plus this counts as a hang

# The shipped model's workspace (GET /model `workspace`; the tests check it) and the documented limits (docs/api.md).
WORKSPACE_MIN = np.array([-0.3, -0.4, 0.0])
WORKSPACE_MAX = np.array([0.3, 0.4, 0.3])
MIN_FOV_DEG, MAX_FOV_DEG = 1.0, 179.0
PRINCIPAL_POINT_MARGIN = 2.0  # image sizes beyond each edge
MAX_SKEW_RATIO = 1.0
MAX_RADIAL, MAX_TANGENTIAL = 100.0, 1.0
MAX_CAMERA_DISTANCE_M = 10.0
ORTHONORMAL_TOL = 1e-4
MIN_VOXEL_SIZE = 0.002
MESH_VOXEL_SIZE = 0.01
BOX_SNAP = 1e-6  # sub-box bounds may leave the workspace by this much
ENCODINGS = ("alpha_f16", "state_u8", "visibility_u8", "occupied_points")
STATES = {0, 1, 255}
DEFAULTED_FIELDS = {"voxel_size"}  # a refusal may name these where the request leaves them to their default

OK, EDGE, BAD = 0, 1, 2


@dataclass
class Grades:
    """The fields of a case that are `edge` (may be refused) or `bad` (must be refused)."""

    edge: set[str] = field(default_factory=set)
    bad: set[str] = field(default_factory=set)

    def add(self, grade: int, name: str) -> None:
        if grade == BAD:
            self.bad.add(name)
        elif grade == EDGE:
            self.edge.add(name)

    @property
    def expect(self) -> str:
        return "reject" if self.bad else "either" if self.edge else "accept"


@dataclass
class FuzzCase:
    transport: str  # "json" | "multipart"
    npz: bool  # Accept: application/x-npz
    request: dict  # the JSON body, or the multipart `request` part (views without `image`)
    images: list[tuple[bytes, str]]  # (bytes, content type) per view
    grades: Grades
    request_id: str | None = None

    @property
    def kind(self) -> str:
        return f"{self.transport}{'+npz' if self.npz else ''}:{self.grades.expect}"


def _pick(draw, wild: int, tame: list, odd: list):
    """One of `tame` (within the limits); one of `odd` (at or past a limit) with probability `wild` %."""
    if odd and draw(st.integers(0, 99)) < wild:
        return draw(st.sampled_from(odd))
    return draw(st.sampled_from(tame))


def _grade(value: float, lo: float, hi: float, band: float) -> int:
    """OK inside [lo, hi] by more than `band`, EDGE within `band` of either end, BAD beyond."""
    if lo + band <= value <= hi - band:
        return OK
    if lo - band <= value <= hi + band:
        return EDGE
    return BAD


def _fov_deg(f: float, size: int) -> float:
    return math.degrees(2.0 * math.atan(0.5 * size / f))


def _focal(fov_deg: float, size: int) -> float:
    return 0.5 * size / math.tan(math.radians(fov_deg) / 2.0)


# ---------------------------------------------------------------- images


def _pixels(seed: int, width: int, height: int, content: str) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if content == "noise":
        return rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    if content == "flat":
        return np.broadcast_to(rng.integers(0, 256, 3, dtype=np.uint8), (height, width, 3)).copy()
    u = np.linspace(0, 1, width)[None, :, None]
    v = np.linspace(0, 1, height)[:, None, None]
    base = 255 * (0.5 * u + 0.5 * v) * rng.uniform(0.3, 1.0, 3)
    return np.clip(base + rng.normal(0, 8, (height, width, 3)), 0, 255).astype(np.uint8)


def encode_image(rgb: np.ndarray, fmt: str, quality: int = 85) -> tuple[bytes, str]:
    """(bytes, content type) of an RGB uint8 image in one of IMAGE_FORMATS."""
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if fmt == "png":
        return cv2.imencode(".png", bgr)[1].tobytes(), "image/png"
    if fmt == "png_gray":
        return cv2.imencode(".png", cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))[1].tobytes(), "image/png"
    if fmt == "png_rgba":
        bgra = np.concatenate([bgr, np.full(bgr.shape[:2] + (1,), 200, np.uint8)], axis=2)
        return cv2.imencode(".png", bgra)[1].tobytes(), "image/png"
    if fmt == "png_16bit":
        return cv2.imencode(".png", bgr.astype(np.uint16) * 257)[1].tobytes(), "image/png"
    buf = io.BytesIO()
    img = Image.fromarray(rgb)
    if fmt == "png_palette":
        img.convert("P", palette=Image.Palette.ADAPTIVE, colors=64).save(buf, "PNG")
        return buf.getvalue(), "image/png"
    if fmt == "jpeg":
        return cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes(), "image/jpeg"
    if fmt == "jpeg_progressive":
        img.save(buf, "JPEG", quality=quality, progressive=True)
    elif fmt == "jpeg_gray":
        img.convert("L").save(buf, "JPEG", quality=quality)
    elif fmt == "jpeg_exif_rotated":  # orientation 6 (rotate 90): ignored, the stored grid is what K describes
        exif = Image.Exif()
        exif[0x0112] = 6
        img.save(buf, "JPEG", quality=quality, exif=exif.tobytes())
    else:
        raise ValueError(fmt)
    return buf.getvalue(), "image/jpeg"


IMAGE_FORMATS = (
    "png",
    "png",
    "jpeg",
    "jpeg_progressive",
    "png_gray",
    "png_rgba",
    "png_16bit",
    "png_palette",
    "jpeg_gray",
    "jpeg_exif_rotated",
)
GREY_FORMATS = ("png_gray", "jpeg_gray")


@st.composite
def image_sizes(draw, max_pixels: int, big: bool, wild: int) -> tuple[int, int]:
    """Mostly 8..96 px a side; sometimes 1..7 px; with `big`, around the pixel limit (at, just under, just over)."""
    kind = _pick(draw, wild, ["small"] * 8 + ["tiny"], ["limit"] if big else [])
    if kind == "small":
        return draw(st.integers(8, 96)), draw(st.integers(8, 96))
    if kind == "tiny":
        return draw(st.integers(1, 7)), draw(st.integers(1, 96))
    w = draw(st.integers(150, 400))
    h = max(1, max_pixels // w + draw(st.sampled_from([-1, 0, 1])))
    return w, h


@st.composite
def images(draw, width: int, height: int, wild: int) -> tuple[bytes, str, str, bool]:
    """(bytes, content type, corruption, grey) of a width x height image; corruption "" or "truncated"; grey: a
    single-channel image (GREY_FORMATS), which the model does not read."""
    seed = draw(st.integers(0, 2**32 - 1))
    content = draw(st.sampled_from(["noise", "smooth", "smooth", "flat"] if width * height <= 10_000 else ["smooth"]))
    fmt = draw(st.sampled_from(IMAGE_FORMATS))
    data, ctype = encode_image(_pixels(seed, width, height, content), fmt, draw(st.integers(30, 95)))
    corruption = _pick(draw, wild // 4, [""], ["truncated"])
    if corruption:
        data = data[: max(40, len(data) // 2)]
    return data, ctype, corruption, fmt in GREY_FORMATS


# ---------------------------------------------------------------- cameras


@st.composite
def intrinsics(draw, width: int, height: int, prefix: str, grades: Grades, wild: int) -> list[list[float]]:
    """K around a plausible field of view; sometimes at or just past a documented limit."""
    kind = _pick(draw, wild, ["plausible"], ["wide_range", "fov_limit", "pp_limit", "skew_limit"])
    fov = draw(st.floats(25.0, 110.0))
    if kind == "wide_range":
        fov = draw(st.floats(0.5, 179.5))
    elif kind == "fov_limit":
        limit = draw(st.sampled_from([MIN_FOV_DEG, MAX_FOV_DEG]))
        fov = limit + draw(st.sampled_from([-0.2, -0.01, -1e-9, 0.0, 1e-9, 0.01, 0.2]))
    fx = _focal(fov, width)
    fy = fx * draw(st.sampled_from([1.0, 1.0, 1.0, draw(st.floats(0.7, 1.4))]))
    cx, cy = width / 2 + draw(st.floats(-3, 3)), height / 2 + draw(st.floats(-3, 3))
    if kind == "pp_limit":
        m = PRINCIPAL_POINT_MARGIN
        cx = draw(st.sampled_from([-m * width, (1 + m) * width])) + draw(st.sampled_from([-2.0, -0.01, 0.0, 0.01, 2.0]))
    skew = 0.0
    if kind == "skew_limit":
        skew = fx * draw(st.sampled_from([-1.05, -1.0, -0.5, 0.3, 1.0, 1.0 + 1e-12, 1.05]))
    elif draw(st.integers(0, 9)) == 0:
        skew = draw(st.floats(-0.2, 0.2)) * fx
    K = [[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
    g = OK
    for f, size, c in ((fx, width, cx), (fy, height, cy)):
        g = max(g, _grade(_fov_deg(f, size), MIN_FOV_DEG, MAX_FOV_DEG, 1e-6))
        margin = PRINCIPAL_POINT_MARGIN * size
        g = max(g, _grade(c, -margin, size + margin, 1.0))  # 1 px: the half-pixel shift of the model-size check
    g = max(g, _grade(abs(skew) / fx, -1.0, MAX_SKEW_RATIO, 1e-9))
    grades.add(g, prefix + "K")
    return K


@st.composite
def distortions(draw, K, width: int, height: int, prefix: str, grades: Grades, wild: int) -> list[float] | None:
    kind = _pick(draw, wild, ["none"] * 4 + ["zeros", "small"], ["strong", "limit"])
    if kind == "none":
        return None
    n = draw(st.sampled_from([4, 5, 8]))
    if kind == "zeros":
        return [0.0] * n
    if kind == "small":
        d = [draw(st.floats(-0.3, 0.3)) for _ in range(n)]
        d[2:4] = [draw(st.floats(-0.01, 0.01)) for _ in range(2)]
    elif kind == "strong":
        d = [draw(st.floats(-MAX_RADIAL, MAX_RADIAL)) for _ in range(n)]
        d[2:4] = [draw(st.floats(-MAX_TANGENTIAL, MAX_TANGENTIAL)) for _ in range(2)]
    else:
        d = [0.0] * n
        i = draw(st.integers(0, n - 1))
        limit = MAX_TANGENTIAL if i in (2, 3) else MAX_RADIAL
        d[i] = draw(st.sampled_from([-1, 1])) * limit * draw(st.sampled_from([1.0, 1.0 + 1e-12, 1.01, 0.999]))
    g = OK
    for i, v in enumerate(d):
        limit = MAX_TANGENTIAL if i in (2, 3) else MAX_RADIAL
        g = max(g, _grade(abs(v), -1.0, limit, 1e-9))
    if g != BAD and any(d):
        # a strong model folds somewhere for most images: whether inside this one is left to the server
        g = max(g, EDGE if kind == "strong" else _fold_grade(np.asarray(K, float), width, height, np.asarray(d, float)))
    grades.add(g, prefix + "distortion")
    return d


def _distorted(xy: np.ndarray, d: np.ndarray) -> np.ndarray:
    """OpenCV's lens model on normalised points (..., 2): the oracle's own copy."""
    k1, k2, p1, p2, k3, k4, k5, k6 = np.concatenate([d, np.zeros(8 - len(d))])
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    return np.stack(
        [x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y], -1
    )


def _fold_grade(K: np.ndarray, width: int, height: int, d: np.ndarray) -> int:
    """Whether every pixel of the image has a ray under the lens model, from the forward model alone: along 360 rays
    from the optical axis in undistorted coordinates the model is followed outwards until its Jacobian turns
    (a fold) or radius 1e3; the distorted image of those end points bounds what has a preimage. OK where the image
    border lies inside that outline by > 1 px, BAD where some border pixel lies outside it by more than 1/8 of
    the image's larger side (the server checks a 33 x 33 pixel lattice), EDGE between."""
    angles = np.linspace(0.0, 2 * np.pi, 360, endpoint=False)
    radii = np.geomspace(1e-4, 1e3, 1500)
    xy = np.stack([np.cos(angles)[:, None] * radii, np.sin(angles)[:, None] * radii], -1)  # (360, 1500, 2)
    with np.errstate(all="ignore"):
        out = _distorted(xy, d)
        step = np.diff(out, axis=1)
        tangent = np.stack([-np.sin(angles), np.cos(angles)], -1)[:, None] * radii[None, :-1, None] * 1e-4
        side = _distorted(xy[:, :-1] + tangent, d) - out[:, :-1]
        det = step[..., 0] * side[..., 1] - step[..., 1] * side[..., 0]
    bad = ~(det > 0) | ~np.all(np.isfinite(step), -1)
    last = np.where(bad.any(1), bad.argmax(1), radii.size - 1)
    outline = out[np.arange(len(angles)), last]  # (360, 2), normalised distorted coordinates
    if not np.all(np.isfinite(outline)):
        return EDGE
    u = np.concatenate(
        [
            np.linspace(-0.5, width - 0.5, 200),
            np.full(200, width - 0.5),
            np.linspace(-0.5, width - 0.5, 200),
            np.full(200, -0.5),
        ]
    )
    v = np.concatenate(
        [
            np.full(200, -0.5),
            np.linspace(-0.5, height - 0.5, 200),
            np.full(200, height - 0.5),
            np.linspace(-0.5, height - 0.5, 200),
        ]
    )
    y = (v - K[1, 2]) / K[1, 1]
    border = np.stack([(u - K[0, 2] - K[0, 1] * y) / K[0, 0], y], -1)
    ring = np.vstack([outline, outline[:1]])
    a, b = ring[:-1], ring[1:]
    inside = np.zeros(len(border), bool)  # even-odd rule against the outline polygon
    for (ax, ay), (bx, by) in zip(a, b, strict=True):
        crosses = (ay > border[:, 1]) != (by > border[:, 1])
        with np.errstate(all="ignore"):
            at = ax + (border[:, 1] - ay) * (bx - ax) / (by - ay)
        inside ^= crosses & (border[:, 0] < at)
    seg = b - a
    t = np.clip(((border[:, None] - a[None]) * seg[None]).sum(-1) / np.maximum((seg**2).sum(-1), 1e-300)[None], 0, 1)
    gap_px = np.linalg.norm(border[:, None] - (a[None] + t[..., None] * seg[None]), axis=-1).min(1) * K[0, 0]
    if np.abs(border).max() >= 3.0:
        # past about 140 deg this outline is too coarse and the server's solver may not reach every corner
        return EDGE
    if np.all(inside & (gap_px > 1.0)):
        return OK
    if np.any(~inside & (gap_px > max(width, height) / 8)):
        return BAD
    return EDGE


def look_at(eye: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """T_world_cam (4, 4): optical z from eye to target, rolled by `roll` rad about it."""
    z = target - eye
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def box_distance(p: np.ndarray) -> float:
    return float(np.linalg.norm(p - np.clip(p, WORKSPACE_MIN, WORKSPACE_MAX)))


def eye_at_distance(start: np.ndarray, direction: np.ndarray, distance: float) -> np.ndarray:
    """The point along the ray from `start` (in the box) in `direction` that lies `distance` m from the box."""
    d = direction / np.linalg.norm(direction)
    lo, hi = 0.0, distance + 2.0  # box_distance(start + t d) grows with t once it is positive
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if box_distance(start + mid * d) < distance else (lo, mid)
    return start + hi * d


def _point_in_box(draw, pad: float = 0.0) -> np.ndarray:
    return np.array([draw(st.floats(lo - pad, hi + pad)) for lo, hi in zip(WORKSPACE_MIN, WORKSPACE_MAX, strict=True)])


@st.composite
def poses(draw, prefix: str, grades: Grades, wild: int) -> dict:
    """{"T_world_cam": ...} or {"T_cam_world": ...}: a look-at pose from around the box, sometimes far or not rigid."""
    target = _point_in_box(draw)
    kind = _pick(draw, wild, ["near"] * 6 + ["inside", "far"], ["distance_limit", "beyond"])
    if kind == "inside":
        eye = _point_in_box(draw)
    else:
        r = {
            "near": (0.3, 2.0),
            "far": (2.0, 9.5),
            "distance_limit": (MAX_CAMERA_DISTANCE_M - 0.02, MAX_CAMERA_DISTANCE_M + 0.02),
            "beyond": (MAX_CAMERA_DISTANCE_M + 0.1, 50.0),
        }[kind]
        d = np.array([draw(st.floats(-1, 1)), draw(st.floats(-1, 1)), draw(st.floats(-0.3, 1))])
        if np.linalg.norm(d) < 1e-3:
            d = np.array([-1.0, 0.0, 0.5])
        eye = eye_at_distance(target, d, draw(st.floats(*r)))
    if np.linalg.norm(target - eye) < 1e-3:
        target = eye + np.array([0.1, 0.0, -0.05])
    if draw(st.integers(0, 9)) == 0:  # looking away from the box
        target = eye + (eye - target)
    T = look_at(eye, target, draw(st.floats(-math.pi, math.pi)))
    g = _grade(box_distance(eye), -1.0, MAX_CAMERA_DISTANCE_M, 1e-6)
    given = draw(st.sampled_from(["T_world_cam", "T_world_cam", "T_cam_world"]))
    M = T if given == "T_world_cam" else np.linalg.inv(T)
    flaw = _pick(draw, wild, ["none"] * 6 + ["jitter"], ["jitter_limit", "skewed", "reflection", "bottom_row"])
    if flaw in ("jitter", "jitter_limit", "skewed"):
        eps = {"jitter": 1e-8, "jitter_limit": ORTHONORMAL_TOL / 2, "skewed": 1e-2}[flaw]
        noise = np.array([[draw(st.floats(-1, 1)) for _ in range(3)] for _ in range(3)])
        M[:3, :3] += eps * noise / max(np.linalg.norm(noise), 1e-9)
    elif flaw == "reflection":
        M[:3, 0] *= -1
    elif flaw == "bottom_row":
        M[3, 0] = draw(st.sampled_from([1e-12, 1e-3]))
    R = M[:3, :3]
    err = float(np.linalg.norm(R.T @ R - np.eye(3)))
    g = max(g, _grade(err, -1.0, ORTHONORMAL_TOL, ORTHONORMAL_TOL / 4))
    if np.linalg.det(R) <= 0 or abs(M[3, 0]) > 1e-9:
        g = BAD
    grades.add(g, prefix + given)
    return {given: M.tolist()}


@st.composite
def cameras(draw, width: int, height: int, prefix: str, grades: Grades, wild: int) -> dict:
    cam = {"K": draw(intrinsics(width, height, prefix, grades, wild)), "width": width, "height": height}
    cam.update(draw(poses(prefix, grades, wild)))
    d = draw(distortions(cam["K"], width, height, prefix, grades, wild))
    if d is not None:
        cam["distortion"] = d
    return cam


# ---------------------------------------------------------------- outputs


def clip_box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Bounds as the server uses them: those within BOX_SNAP outside the workspace lie on its face."""
    return np.maximum(np.asarray(lo, float), WORKSPACE_MIN), np.minimum(np.asarray(hi, float), WORKSPACE_MAX)


def grid_shape(lo, hi, size: float) -> tuple[int, int, int]:
    """The server's grid shape over [lo, hi] (occupancy/grid.py: ceil with a 1e-6 snap, at least 1)."""
    lo, hi = clip_box(lo, hi)
    extent = (hi - lo) / size
    return tuple(int(n) for n in np.maximum(np.ceil(extent - 1e-6), 1))


@st.composite
def voxel_specs(draw, max_voxels: int, grades: Grades, wild: int) -> dict:
    spec: dict = {}
    where = "outputs.voxels."
    size_kind = _pick(draw, wild, ["none", "coarse", "coarse", "any"], ["limit"])
    if size_kind == "coarse":
        spec["voxel_size"] = draw(st.floats(0.02, 0.3))
    elif size_kind == "any":
        spec["voxel_size"] = 10 ** draw(st.floats(math.log10(MIN_VOXEL_SIZE), math.log10(0.8)))
    elif size_kind == "limit":
        spec["voxel_size"] = draw(st.sampled_from([0.0015, MIN_VOXEL_SIZE, 0.8, 0.8 * (1 + 1e-12), 0.9]))
    box_kind = _pick(draw, wild, ["whole", "sub", "sub", "faces"], ["outside", "inverted"])
    lo, hi = WORKSPACE_MIN.copy(), WORKSPACE_MAX.copy()
    g_box = OK
    if box_kind == "sub":
        a, b = _point_in_box(draw), _point_in_box(draw)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        if np.any(hi - lo < 1e-4):
            hi = np.minimum(lo + 0.01, WORKSPACE_MAX + 0.5 * BOX_SNAP)
            lo = hi - 0.01
    elif box_kind == "faces":
        lo = lo - draw(st.sampled_from([0.0, 0.5 * BOX_SNAP]))
        hi = hi + draw(st.sampled_from([0.0, 0.5 * BOX_SNAP]))
    elif box_kind == "outside":
        lo = lo - np.array([0.0, 0.0, draw(st.sampled_from([1e-3, 0.1]))])
        g_box = BAD
    elif box_kind == "inverted":
        lo, hi = hi, lo
        g_box = BAD
    if box_kind != "whole":
        spec["bounds_min"], spec["bounds_max"] = lo.tolist(), hi.tolist()
        grades.add(g_box, where + "bounds_min")
        grades.add(g_box, where + "bounds_max")
    size = spec.get("voxel_size", 0.02)  # the model's native resolution by default
    g_size = _grade(size, MIN_VOXEL_SIZE, float(np.max(WORKSPACE_MAX - WORKSPACE_MIN)), 1e-9)
    if g_box == OK and g_size != BAD:
        n = int(np.prod(grid_shape(lo, hi, size)))
        g_size = max(g_size, BAD if n > max_voxels * 1.01 else EDGE if n > max_voxels * 0.99 else OK)
    grades.add(g_size, where + "voxel_size")
    if draw(st.booleans()):
        spec["threshold"] = draw(st.sampled_from([1.0, 1e-6, draw(st.floats(0.01, 0.99))]))
    spec["encoding"] = draw(st.lists(st.sampled_from(ENCODINGS), min_size=1, max_size=4))
    return spec


@st.composite
def depth_specs(draw, max_depth_pixels: int, max_rgb_pixels: int, grades: Grades, wild: int) -> list[dict]:
    n = draw(st.integers(1, 3))
    specs, pixels, rgb_pixels = [], 0, 0
    for j in range(n):
        if _pick(draw, wild, [False], [True]):  # around the pixel limit
            w = draw(st.integers(100, 200))
            h = max(1, max_depth_pixels // w + draw(st.sampled_from([-1, 0, 1])))
            rgb = False
        else:
            w, h = draw(st.integers(1, 48)), draw(st.integers(1, 48))
            rgb = w * h <= 32 * 32 and draw(st.booleans())
        spec = draw(cameras(w, h, f"outputs.depth[{j}].", grades, wild))
        if rgb or draw(st.booleans()):
            spec["rgb"] = rgb
        specs.append(spec)
        pixels += w * h
        rgb_pixels += w * h if rgb else 0
    over = pixels > max_depth_pixels or rgb_pixels > max_rgb_pixels
    grades.add(BAD if over else OK, "outputs.depth")
    return specs


@st.composite
def point_specs(draw, max_points: int, grades: Grades, wild: int):
    kind = _pick(draw, wild, ["few", "few", "few", "empty"], ["limit"])
    n = {"few": draw(st.integers(1, 50)), "empty": 0, "limit": max_points + draw(st.sampled_from([-1, 0, 1]))}[kind]
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    pts = rng.uniform(WORKSPACE_MIN - 0.1, WORKSPACE_MAX + 0.1, (n, 3))
    if n and draw(st.booleans()):  # exactly on the box's faces and corners
        pts[: min(n, 2)] = [WORKSPACE_MIN, WORKSPACE_MAX][: min(n, 2)]
    grades.add(BAD if n > max_points else OK, "outputs.points")
    form = draw(st.sampled_from(["list", "list", "float32", "float64", "int16"]))
    if form == "list":
        return pts.tolist()
    if form == "int16":
        pts = np.round(pts)
    a = pts.astype(form)
    return {"dtype": form, "shape": [n, 3], "data": base64.b64encode(a.astype(a.dtype.newbyteorder("<"))).decode()}


@st.composite
def output_specs(draw, limits: dict, grades: Grades, wild: int) -> dict | None:
    if draw(st.integers(0, 9)) == 0:  # omitted: a state grid of the whole workspace at the native resolution
        return None
    out: dict = {}
    if draw(st.integers(0, 9)) < 7:
        out["voxels"] = draw(voxel_specs(limits["max_voxels"], grades, wild))
    if draw(st.integers(0, 9)) < 4:
        out["depth"] = draw(depth_specs(limits["max_depth_pixels"], limits["max_rgb_pixels"], grades, wild))
    if draw(st.integers(0, 9)) < 5:
        out["points"] = draw(point_specs(limits["max_points"], grades, wild))
    if _pick(draw, wild // 4, [False], [True]):
        out["mesh"] = True
        n = int(np.prod(grid_shape(WORKSPACE_MIN, WORKSPACE_MAX, MESH_VOXEL_SIZE)))
        grades.add(BAD if n > limits["max_voxels"] else OK, "outputs.mesh")
    return out


# ---------------------------------------------------------------- whole requests


@st.composite
def fuzz_cases(draw, limits: dict) -> FuzzCase:
    """A POST /occupancy request for a server with these `limits` (GET /model `limits`)."""
    grades = Grades()
    # percent chance of each part being at or past a limit: a third of the cases stay within every limit
    wild = draw(st.sampled_from([0, 0, 0, 3, 8, 20]))
    transport = draw(st.sampled_from(["json", "json", "multipart"]))
    n_views = draw(st.sampled_from([1, 1, 1, 2, 2, 3, 4, min(8, limits["max_views"])]))
    views, imgs = [], []
    for i in range(n_views):
        prefix = f"views[{i}]."
        image_field = prefix + "image" if transport == "json" else f"image_{i}"
        w, h = draw(image_sizes(limits["max_image_pixels"], n_views == 1, wild))
        data, ctype, corruption, grey = draw(images(w, h, wild))
        if corruption:
            grades.add(EDGE, image_field)  # a truncated JPEG may still decode
        if grey:
            grades.add(BAD, image_field)
        grades.add(BAD if w * h > limits["max_image_pixels"] else OK, image_field)
        declared_w = w
        if _pick(draw, wild // 4, [False], [True]):  # the declared size differs from the image's
            declared_w = w + 1
            grades.add(BAD, image_field)
        view = draw(cameras(declared_w, h, prefix, grades, wild))
        if draw(st.integers(0, 3)) == 0:
            view["name"] = draw(st.text(max_size=20))
        if transport == "json":
            view["image"] = base64.b64encode(data).decode()
        views.append(view)
        imgs.append((data, ctype))
    request: dict = {"views": views}
    frame = _pick(draw, wild // 4, [None, "world"], ["base_link"])
    if frame is not None:
        request["frame_id"] = frame
        grades.add(BAD if frame != "world" else OK, "frame_id")
    outputs = draw(output_specs(limits, grades, wild))
    if outputs is not None or draw(st.booleans()):
        request["outputs"] = outputs
    request_id = draw(st.sampled_from([None, None, "fuzz-" + str(draw(st.integers(0, 10**6)))]))
    return FuzzCase(transport, draw(st.integers(0, 3)) == 0, request, imgs, grades, request_id)


# ---------------------------------------------------------------- sending


@dataclass
class Answer:
    status: int
    headers: httpx.Headers
    body: bytes
    elapsed_s: float
    error: str | None = None  # a transport error (no answer)


def send(client: httpx.Client, url: str, case: FuzzCase, headers: dict | None = None, timeout: float = 30.0) -> Answer:
    h = dict(headers or {})
    if case.npz:
        h["Accept"] = "application/x-npz"
    if case.request_id:
        h["X-Request-ID"] = case.request_id
    t0 = time.perf_counter()
    try:
        if case.transport == "json":
            body = json.dumps(case.request).encode()
            h["Content-Type"] = "application/json"
            r = client.post(url + "/occupancy", content=body, headers=h, timeout=timeout)
        else:
            files = [("request", (None, json.dumps(case.request), "application/json"))]
            for i, (data, ctype) in enumerate(case.images):
                files.append((f"image_{i}", (f"view_{i}{'.png' if ctype == 'image/png' else '.jpg'}", data, ctype)))
            r = client.post(url + "/occupancy", files=files, headers=h, timeout=timeout)
    except httpx.HTTPError as e:
        return Answer(0, httpx.Headers(), b"", time.perf_counter() - t0, f"{type(e).__name__}: {e}")
    return Answer(r.status_code, r.headers, r.content, time.perf_counter() - t0)


# ---------------------------------------------------------------- checking


_TOKEN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]")


def names_request_field(name: str, case: FuzzCase) -> bool:
    """Whether a 422's `field` is a path into the request. The cases hold every required field, so a refusal names
    a field they lack only where its default is what is refused (`voxel_size`: the native resolution)."""
    if case.transport == "multipart" and re.fullmatch(r"image_\d+", name):
        return int(name[6:]) < len(case.images)
    if name in ("body", "request"):
        return True
    steps = [m.group(1) or int(m.group(2)) for m in _TOKEN.finditer(name.replace(".", " "))]
    node = case.request
    for k, step in enumerate(steps):
        if isinstance(step, int):
            if not isinstance(node, list) or step >= len(node):
                return False
        elif not isinstance(node, dict) or step not in node:
            return isinstance(node, dict) and k == len(steps) - 1 and step in DEFAULTED_FIELDS
        node = node[step]
    return True


def _matches(name: str, fields: set[str]) -> bool:
    return any(name == f or name.startswith(f + ".") or name.startswith(f + "[") for f in fields)


def _array(a: dict, dtype: str, shape: tuple | None, where: str, problems: list[str]) -> np.ndarray | None:
    try:
        raw = base64.b64decode(a["data"], validate=True)
        arr = np.frombuffer(raw, np.dtype(a["dtype"]).newbyteorder("<")).reshape(a["shape"])
    except (KeyError, TypeError, ValueError) as e:
        problems.append(f"{where}: not a valid array ({e})")
        return None
    return _check_array(arr, dtype, shape, where, problems)


def _check_array(arr: np.ndarray, dtype: str, shape: tuple | None, where: str, problems: list[str]):
    if arr.dtype.name != dtype:
        problems.append(f"{where}: dtype {arr.dtype.name}, expected {dtype}")
    if shape is not None and tuple(arr.shape) != tuple(shape):
        problems.append(f"{where}: shape {list(arr.shape)}, expected {list(shape)}")
        return None
    return arr


def _expected_outputs(case: FuzzCase) -> dict:
    outputs = case.request.get("outputs", None)
    if outputs is None:
        return {"voxels": {"encoding": ["state_u8"]}}
    return outputs


def check_ok_body(case: FuzzCase, answer: Answer, problems: list[str]) -> None:
    """The documented shapes of a 200 (JSON or .npz) for what the case asked for."""
    ctype = answer.headers.get("content-type", "")
    arrays: dict[str, np.ndarray] = {}
    if case.npz:
        if not ctype.startswith("application/x-npz"):
            problems.append(f"200 with Accept npz has content type {ctype!r}")
            return
        with np.load(io.BytesIO(answer.body), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop("meta")))
    else:
        if not ctype.startswith("application/json"):
            problems.append(f"200 has content type {ctype!r}")
            return
        meta = json.loads(answer.body)

    def arr(group: str, key: str, dtype: str, shape, obj: dict | None):
        where = f"{group}.{key}"
        if case.npz:
            name = f"{group}_{key}" if group != "depth" else key
            if name not in arrays:
                problems.append(f"{name}: missing from the npz")
                return None
            return _check_array(arrays.pop(name), dtype, shape, name, problems)
        if obj is None or obj.get(key) is None:
            problems.append(f"{where}: missing")
            return None
        return _array(obj[key], dtype, shape, where, problems)

    if meta.get("request_id") != answer.headers.get("x-request-id"):
        problems.append("request_id differs from X-Request-ID")
    if case.request_id and meta.get("request_id") != case.request_id:
        problems.append("request_id is not the X-Request-ID sent")
    if meta.get("frame_id") != case.request.get("frame_id", "world"):
        problems.append(f"frame_id {meta.get('frame_id')!r}")
    views = case.request["views"]
    cams = meta.get("cameras", [])
    if len(cams) != len(views):
        problems.append(f"{len(cams)} cameras echoed for {len(views)} views")
    for i, (echo, view) in enumerate(zip(cams, views, strict=False)):
        given = "T_world_cam" if "T_world_cam" in view else "T_cam_world"
        T = np.asarray(view[given]) if given == "T_world_cam" else np.linalg.inv(np.asarray(view[given]))
        if echo.get("index") != i or echo.get("pose_given") != given:
            problems.append(f"cameras[{i}]: index or pose_given wrong: {echo.get('index')}, {echo.get('pose_given')}")
        # a pose is rigid to ORTHONORMAL_TOL: the server inverts T_cam_world as if it were exactly rigid
        tol = 1e-6 + 2 * ORTHONORMAL_TOL * float(np.abs(T[:3, 3]).max())
        if not np.allclose(echo.get("center_world"), T[:3, 3], atol=tol):
            problems.append(f"cameras[{i}].center_world {echo.get('center_world')} != {T[:3, 3].tolist()}")
    if not all(isinstance(v, int | float) for v in meta.get("timing_ms", {}).values()):
        problems.append("timing_ms holds a non-number")

    outputs = _expected_outputs(case)
    vx_spec = outputs.get("voxels")
    vx = meta.get("voxels")
    if (vx_spec is None) != (vx is None):
        problems.append(f"voxels {'missing' if vx is None else 'not asked for'}")
    elif vx_spec is not None:
        size = vx_spec.get("voxel_size") or 0.02
        lo = vx_spec.get("bounds_min") or WORKSPACE_MIN
        hi = vx_spec.get("bounds_max") or WORKSPACE_MAX
        shape = grid_shape(lo, hi, size)
        grid = vx.get("grid", {})
        if tuple(grid.get("shape", ())) != shape:
            problems.append(f"voxels.grid.shape {grid.get('shape')}, expected {list(shape)}")
        origin, voxel_size = grid.get("origin"), grid.get("voxel_size")
        if not np.allclose(origin, clip_box(lo, hi)[0], atol=1e-12) or not math.isclose(voxel_size, size):
            problems.append(f"voxels.grid origin/voxel_size {grid.get('origin')}, {grid.get('voxel_size')}")
        enc = set(vx_spec.get("encoding", ["state_u8"]))
        shape = tuple(grid.get("shape", shape))
        state = alpha = None
        if "state_u8" in enc:
            state = arr("voxels", "state", "uint8", shape, vx)
            if state is not None and not set(np.unique(state).tolist()) <= STATES:
                problems.append(f"voxels.state holds {sorted(set(np.unique(state).tolist()) - STATES)}")
        if "alpha_f16" in enc:
            alpha = arr("voxels", "alpha", "float16", shape, vx)
            if alpha is not None and not (np.all(np.isfinite(alpha)) and alpha.min() >= 0 and alpha.max() <= 1):
                problems.append("voxels.alpha outside [0, 1]")
        if "visibility_u8" in enc:
            vis = arr("voxels", "visibility", "uint8", shape, vx)
            if vis is not None and vis.size and vis.max() > len(views):
                problems.append(f"voxels.visibility {vis.max()} > {len(views)} views")
        if "occupied_points" in enc:
            occ = arr("voxels", "occupied_points", "float32", None, vx)
            if occ is not None:
                if occ.ndim != 2 or occ.shape[1] != 3:
                    problems.append(f"voxels.occupied_points shape {list(occ.shape)}")
                elif state is not None and len(occ) < int((state == 1).sum()):
                    problems.append(f"{len(occ)} occupied points < {(state == 1).sum()} occupied voxels")
        absent = {"state_u8": "state", "alpha_f16": "alpha", "visibility_u8": "visibility"}
        for e, key in absent.items():
            present = f"voxels_{key}" in arrays if case.npz else vx.get(key) is not None
            if e not in enc and present:
                problems.append(f"voxels.{key} given but not asked for")

    depth_specs = outputs.get("depth") or []
    depth = meta.get("depth", [])
    if len(depth) != len(depth_specs):
        problems.append(f"{len(depth)} depth maps for {len(depth_specs)} cameras")
    for j, (d, spec) in enumerate(zip(depth, depth_specs, strict=False)):
        hw = (spec["height"], spec["width"])
        if (d.get("index"), d.get("height"), d.get("width")) != (j, *hw):
            problems.append(f"depth[{j}]: index/size {d.get('index')}, {d.get('width')}x{d.get('height')}")
        key = f"depth_{j}"
        z = _check_array(arrays.pop(key), "float32", hw, key, problems) if key in arrays else None
        if not case.npz:
            z = _array(d["depth"], "float32", hw, f"depth[{j}].depth", problems) if "depth" in d else None
        if z is None:
            problems.append(f"depth[{j}]: no depth map")
        elif np.any(z[np.isfinite(z)] <= 0) or np.any(np.isinf(z)):
            problems.append(f"depth[{j}]: non-positive or infinite depth")
        want_rgb = bool(spec.get("rgb"))
        has_rgb = (f"{key}_rgb" in arrays) if case.npz else d.get("rgb") is not None
        if want_rgb != has_rgb:
            problems.append(f"depth[{j}].rgb {'missing' if want_rgb else 'not asked for'}")
        elif want_rgb:
            if case.npz:
                _check_array(arrays.pop(f"{key}_rgb"), "uint8", (*hw, 3), f"{key}_rgb", problems)
            else:
                _array(d["rgb"], "uint8", (*hw, 3), f"depth[{j}].rgb", problems)

    pts = outputs.get("points")
    if pts is not None:
        if isinstance(pts, dict):
            p = np.frombuffer(base64.b64decode(pts["data"]), np.dtype(pts["dtype"]).newbyteorder("<"))
            p = p.reshape(pts["shape"]).astype(float)
        else:
            p = np.asarray(pts, float).reshape(-1, 3)
        n = len(p)
        a = arr("points", "alpha", "float32", (n,), meta.get("points"))
        inside = arr("points", "inside", "bool", (n,), meta.get("points"))
        if inside is not None:
            want = np.all((p >= WORKSPACE_MIN) & (p <= WORKSPACE_MAX), axis=1)
            if not np.array_equal(inside, want):
                problems.append("points.inside differs from the workspace box")
            if a is not None and (np.any(a[~inside] != 0) or np.any(~np.isfinite(a)) or np.any((a < 0) | (a > 1))):
                problems.append("points.alpha not in [0, 1] or non-zero outside the box")
    elif meta.get("points") is not None or "points_alpha" in arrays:
        problems.append("points given but not asked for")

    if outputs.get("mesh"):
        if case.npz:
            ply = arrays.pop("mesh_ply", None)
            ply = None if ply is None else ply.tobytes()
        else:
            mesh = meta.get("mesh") or {}
            ply = base64.b64decode(mesh["data"]) if "data" in mesh else None
            if ply is not None and mesh.get("bytes") != len(ply):
                problems.append("mesh.bytes differs from its data")
        if not ply or not ply.startswith(b"ply"):
            problems.append("mesh: missing or not a PLY")


def check_answer(case: FuzzCase, answer: Answer, deadline_s: float) -> list[str]:
    """What is wrong with `answer` to `case` (empty: nothing). `deadline_s`: the server's request_timeout_s."""
    problems: list[str] = []
    if answer.error:
        return [f"no answer after {answer.elapsed_s:.1f} s: {answer.error}"]
    if answer.elapsed_s > deadline_s + SLACK_S:
        problems.append(f"answered after {answer.elapsed_s:.1f} s, past the deadline of {deadline_s} s + {SLACK_S} s")
    status, expect = answer.status, case.grades.expect
    if "x-request-id" not in answer.headers:
        problems.append("no X-Request-ID")
    if status == 503:
        if not answer.headers.get("retry-after", "").isdigit():
            problems.append("503 without a Retry-After of whole seconds")
        return problems
    if status == 422:
        try:
            detail = json.loads(answer.body)["detail"]
            name = detail[0]["field"]
        except (ValueError, KeyError, IndexError, TypeError):
            return [*problems, f"422 without detail[0].field: {answer.body[:300]!r}"]
        if not names_request_field(name, case):
            problems.append(f"422 names {name!r}, not a field of the request ({detail[0].get('problem')})")
        elif expect == "accept":
            problems.append(f"a valid request refused: 422 {name}: {detail[0].get('problem')}")
        elif not _matches(name, case.grades.bad | case.grades.edge):
            problems.append(
                f"422 names {name!r} ({detail[0].get('problem')}); expected one of "
                f"{sorted(case.grades.bad | case.grades.edge)}"
            )
        return problems
    if status == 200:
        if expect == "reject":
            problems.append(f"200 for a request with invalid {sorted(case.grades.bad)}")
            return problems
        try:
            check_ok_body(case, answer, problems)
        except (ValueError, KeyError, TypeError) as e:
            problems.append(f"200 body unreadable: {type(e).__name__}: {e}")
        return problems
    return [*problems, f"status {status}: {answer.body[:300]!r}"]


# ---------------------------------------------------------------- runs


def fuzz(
    url: str,
    headers: dict,
    limits: dict,
    examples: int,
    seed: int,
    record: Callable[[FuzzCase, Answer, list[str]], None],
) -> None:
    """Send `examples` cases from `fuzz_cases(limits)` (seeded; no shrinking) and `record` each answer's problems."""
    deadline_s = float(limits["request_timeout_s"])
    with httpx.Client() as client:

        @hypothesis_seed(seed)
        @settings(
            max_examples=examples,
            deadline=None,
            database=None,
            phases=[Phase.generate],
            suppress_health_check=list(HealthCheck),
        )
        @given(st.data())
        def run(data):
            case = data.draw(fuzz_cases(limits))
            answer = send(client, url, case, headers, timeout=deadline_s + 3 * SLACK_S)
            record(case, answer, check_answer(case, answer, deadline_s))

        run()


def schemathesis_exe() -> list[str]:
    exe = Path(sys.executable).with_name("schemathesis")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("schemathesis")
    return [found] if found else [sys.executable, "-m", "schemathesis.cli"]


def schemathesis_command(url: str, key: str | None, max_examples: int, seed: int, deadline_s: float) -> list[str]:
    """`schemathesis run` of openapi/openapi.json against `url` with every check and tests/schemathesis.toml; an
    answer later than the deadline plus SLACK_S fails (max_response_time)."""
    return [
        *schemathesis_exe(),
        "--config-file",
        str(SCHEMATHESIS_CONFIG),
        "run",
        str(OPENAPI),
        "--url",
        url,
        *(["-H", f"Authorization: Bearer {key}"] if key else []),
        "--checks",
        "all",
        "--max-response-time",
        str(deadline_s + SLACK_S),
        "--max-examples",
        str(max_examples),
        "--seed",
        str(seed),
        "--workers",
        "1",
        "--no-color",
        "--request-timeout",
        str(deadline_s + 3 * SLACK_S),
        "--generation-database",
        "none",
        "--continue-on-failure",
    ]


def schemathesis_generated(output: str) -> int | None:
    """The number of generated cases from schemathesis' summary."""
    m = re.search(r"(\d+) generated", output)
    return int(m.group(1)) if m else None


def server_requests(log_text: str) -> list[dict]:
    """The request lines of a server's JSON-lines log (status, duration_ms, path, ...)."""
    out = []
    for line in log_text.splitlines():
        try:
            entry = json.loads(line)
        except ValueError:
            continue
        if entry.get("msg") == "request" and "status" in entry:
            out.append(entry)
    return out
