"""The wire format of the workspace-occupancy API, defined once for the service, the engine and this client.

numpy only (no torch, no onnxruntime, no HTTP library), so that the client installs without the model's stack and
the server imports the same definitions. Conventions are the project's (CONVENTIONS.md): metres, the world frame of
the workspace, the OpenCV optical camera frame (x right, y down, z forward), ``T_world_cam`` maps camera to world
coordinates (``p_world = T_world_cam @ p_cam``), 3x3 and 4x4 matrices are row-major.

What lives here:
  * arrays in JSON: ``{"dtype", "shape", "data"}`` with ``data`` the base64 of little-endian C-order bytes;
  * the encodings an answer can carry, the view-count bounds and the limits a client must know before it sends;
  * error field paths (``views[2].T_world_cam``) from location tuples;
  * image sniffing: the format and the size from a PNG or JPEG header, without decoding;
  * rigid poses in the optical-frame convention (`look_at`, `invert_pose`);
  * the scene-folder format: `SceneFile.read` parses a folder's cameras.json.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import difflib
import json
import math
import re
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, Self

import numpy as np

# ---------------------------------------------------------------- arrays

DTYPES = ("bool", "uint8", "uint16", "int16", "int32", "int64", "float16", "float32", "float64")


class ArrayError(ValueError):
    """A malformed array payload; `field` names the offending part (dtype, shape or data: relative to the array's own
    field) and `problem` says what is wrong."""

    def __init__(self, field_name: str, problem: str):
        super().__init__(f"{field_name}: {problem}")
        self.field = field_name
        self.problem = problem


def b64encode(data: bytes) -> str:
    """Standard base64 with padding, as ASCII text."""
    return base64.b64encode(data).decode("ascii")


def b64decode(text: str, field_name: str = "data") -> bytes:
    """Strict base64 (standard alphabet, padding required); a ``data:...;base64,`` prefix and line breaks (as the
    ``base64`` tool writes) are accepted. ArrayError naming `field_name` otherwise."""
    if text.startswith("data:") and "," in text[:100]:
        text = text.split(",", 1)[1]
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as e:
        squeezed = "".join(text.split())
        if squeezed != text:
            try:
                return base64.b64decode(squeezed, validate=True)
            except (binascii.Error, ValueError):
                pass
        raise ArrayError(field_name, f"is not valid base64 ({e})") from None


def encode_array(array) -> dict:
    """numpy array (any shape, a dtype of DTYPES) -> ``{"dtype", "shape", "data"}``; TypeError for other dtypes."""
    a = np.asarray(array)
    if a.dtype.name not in DTYPES:
        raise TypeError(f"cannot send an array of dtype {a.dtype}; use one of {list(DTYPES)}")
    le = a.astype(a.dtype.newbyteorder("<"), copy=False)
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": b64encode(np.ascontiguousarray(le).tobytes())}


def decode_array(obj: Mapping) -> np.ndarray:
    """``{"dtype", "shape", "data"}`` -> a fresh ndarray in native byte order; ArrayError names dtype, shape or data."""
    for key in ("dtype", "shape", "data"):
        if key not in obj:
            raise ArrayError(key, "missing: an array is {dtype, shape, data}")
    dtype = obj["dtype"]
    if dtype not in DTYPES:
        raise ArrayError("dtype", f"unknown dtype {dtype!r}; choose from {list(DTYPES)}")
    try:
        dims = [int(n) for n in obj["shape"]]
    except (TypeError, ValueError):
        raise ArrayError("shape", f"must be a list of sizes, got {obj['shape']!r}") from None
    if any(n < 0 for n in dims):
        raise ArrayError("shape", f"must hold non-negative sizes, got {dims}")
    if not isinstance(obj["data"], str):
        raise ArrayError("data", f"must be base64 text, got {type(obj['data']).__name__}")
    raw = b64decode(obj["data"], "data")
    dt = np.dtype(dtype).newbyteorder("<")
    count = math.prod(dims)  # Python integers: no product of huge sizes wraps around to a small one
    if count * dt.itemsize != len(raw):
        needs = count * dt.itemsize
        raise ArrayError("data", f"holds {len(raw)} bytes, but dtype {dtype} with shape {dims} needs {needs}")
    return np.frombuffer(raw, dt).reshape(dims).astype(dt.newbyteorder("="))


# ---------------------------------------------------------------- what a request may ask for

# outputs.voxels.encoding
VOXEL_ENCODINGS = ("alpha_f16", "state_u8", "visibility_u8", "occupied_points", "occupied_points_pc2", "octomap_bt")
# outputs.esdf.encoding
ESDF_ENCODINGS = ("distance_f32", "gradient_f32")
# what a voxel seen by no source view counts as in a distance field (outputs.esdf / outputs.collision unknown_as)
UNKNOWN_POLICIES = ("occupied", "free")
DEFAULT_UNKNOWN_AS = "occupied"
# a state grid: free, occupied (alpha >= threshold), unknown (outside every source view's frustum)
STATE_FREE, STATE_OCCUPIED, STATE_UNKNOWN = 0, 1, 255
DEFAULT_THRESHOLD = 0.5  # alpha at or above which a voxel is occupied
# the smallest threshold: below float32's resolution of alpha, alpha 0 would count as occupied
MIN_THRESHOLD = 1e-6

# ---------------------------------------------------------------- bounds every server enforces

MIN_VIEWS, MAX_VIEWS = 1, 8  # source views of one request; a server may allow fewer (GET /model: limits.max_views)
MAX_IMAGE_SIDE = 16384  # px, width and height of any camera
MAX_DEPTH_CAMERAS = 16  # outputs.depth
MAX_CAMERA_DISTANCE_M = 10.0  # camera centres lie within this distance of the workspace box
# query points and sphere centres lie within this distance of their frame's origin (farther ones are nowhere near a
# workspace, and a frame's transform of them stays finite)
MAX_POINT_DISTANCE_M = 1e6
MIN_VOXEL_SIZE = 0.002  # m, outputs.voxels.voxel_size
MIN_ESDF_VOXEL_SIZE = 0.005  # m, outputs.esdf.voxel_size and outputs.collision.voxel_size
DEFAULT_ESDF_VOXEL_SIZE = 0.01  # m
MIN_MAX_DISTANCE = 0.001  # m; every |distance| is at least half a voxel (>= 2.5 mm), a smaller cap keeps the sign only
MAX_MAX_DISTANCE = 10.0  # m; larger caps change nothing in a workspace this size
DEFAULT_MAX_DISTANCE = 0.2  # m
# pose_refinement: the expected calibration error of each source pose (standard deviations); it corrects a few mm
# and tenths of a degree, not unknown poses; the smallest sigmas keep the poses as given (1 um, 1e-6 degrees)
DEFAULT_POSE_SIGMA_M, MIN_POSE_SIGMA_M, MAX_POSE_SIGMA_M = 0.002, 1e-6, 0.01
DEFAULT_POSE_SIGMA_DEG, MIN_POSE_SIGMA_DEG, MAX_POSE_SIGMA_DEG = 0.3, 1e-6, 1.0

# ---------------------------------------------------------------- error locations

Loc = tuple[str | int, ...]


def field_path(loc: Iterable[str | int]) -> str:
    """A location as the API's errors name it: ``("views", 2, "T_world_cam")`` -> ``"views[2].T_world_cam"``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


# ---------------------------------------------------------------- images

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
MEDIA_TYPES = {"png": "image/png", "jpeg": "image/jpeg"}
# JPEG start-of-frame markers, which carry the image size (not DHT c4, JPG c8, DAC cc)
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def image_format(data: bytes) -> str | None:
    """ "png" or "jpeg" from the magic bytes; None for anything else."""
    if data.startswith(PNG_MAGIC):
        return "png"
    if data.startswith(JPEG_MAGIC):
        return "jpeg"
    return None


def header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) in px from a PNG IHDR or a JPEG SOF segment; None when there is no readable header.

    A JPEG's frame header is found as libjpeg finds it (`_jpeg_frame_size`), so that the size read here is the size
    the decoder will allocate."""
    fmt = image_format(data)
    if fmt == "png":
        if len(data) < 24 or data[12:16] != b"IHDR":
            return None
        width, height = struct.unpack(">II", data[16:24])
        return int(width), int(height)
    if fmt == "jpeg":
        return _jpeg_frame_size(data)
    return None


# a marker as libjpeg's next_marker reads it: an FF followed by any byte but 00 and FF (bytes between markers, FF
# fill and stuffed FF 00 pairs are skipped); one C-speed search however long the run of skipped bytes
_JPEG_NEXT_MARKER = re.compile(rb"\xff[^\x00\xff]")
# segments with a length that libjpeg reads or skips before the frame header: DHT, DAC, DNL, DQT, DRI, APPn, COM
_JPEG_SEGMENTS = {0xC4, 0xCC, 0xDC, 0xDB, 0xDD, *range(0xE0, 0xF0), 0xFE}
_JPEG_NO_LENGTH = {0x01, *range(0xD0, 0xD8)}  # TEM, RST0-7
MAX_JPEG_SEGMENTS = 1024  # before the frame header; an encoder writes about 10
MAX_JPEG_GAP = 4096  # bytes skipped before one marker (an encoder writes none): the search's window


def _jpeg_frame_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) of the first SOF segment after SOI, reached as libjpeg's read_markers reaches it; None where
    libjpeg would stop first (a second SOI, SOS or EOI before any frame header, an unknown marker, a truncated
    segment), after MAX_JPEG_SEGMENTS segments or more than MAX_JPEG_GAP bytes before a marker."""
    i, n = 2, len(data)
    for _ in range(MAX_JPEG_SEGMENTS):
        found = _JPEG_NEXT_MARKER.search(data, i, i + MAX_JPEG_GAP + 2)
        if found is None:
            return None
        marker, i = data[found.start() + 1], found.end()
        if marker in _JPEG_NO_LENGTH:
            continue
        if i + 2 > n:
            return None
        (seg_len,) = struct.unpack(">H", data[i : i + 2])
        if seg_len < 2:
            return None
        if marker in _JPEG_SOF:
            if i + 7 > n:
                return None
            height, width = struct.unpack(">HH", data[i + 3 : i + 7])
            return int(width), int(height)
        if marker not in _JPEG_SEGMENTS:
            return None
        i += seg_len
    return None


# ---------------------------------------------------------------- poses


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """`T_world_cam` (4, 4) of an optical frame at `eye` (3,) whose z axis points at `target` (3,), x right and y down
    with respect to `up` (3,) (world, m)."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def invert_pose(T) -> np.ndarray:
    """The inverse (4, 4) float64 of a rigid transform (4, 4): `T_cam_world = invert_pose(T_world_cam)` and back."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


# ---------------------------------------------------------------- scene folders

SCENE_FILE = "cameras.json"


class SceneFileError(ValueError):
    """A scene folder whose cameras.json cannot be read; the message starts with the file's path."""

    def __init__(self, path: Path | str, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


@dataclass(frozen=True)
class CameraEntry:
    """One camera of cameras.json, as the file gives it: K (3, 3) px, the image size (px), `T_world_cam` (4, 4)
    (camera -> world, m), OpenCV distortion (4, 5 or 8 numbers, or None), the role (eye_left, eye_right, head_rgbd,
    static_rgbd) and the head-pose index. Values are not validated beyond their type: `occupancy.camera.Camera`
    (or the server) checks the geometry."""

    name: str
    K: np.ndarray
    width: int
    height: int
    T_world_cam: np.ndarray
    distortion: np.ndarray | None
    role: str | None
    head_pose: int | None


class _HasRole(Protocol):
    role: str | None
    head_pose: int | None


def find_cameras(cameras: Mapping[str, _HasRole], role: str, head_pose: int | None = None) -> list[str]:
    """Names of the cameras with `role` (and `head_pose`, when given), in order."""
    return [n for n, c in cameras.items() if c.role == role and (head_pose is None or c.head_pose == head_pose)]


CAMERA_KEYS = tuple(f.name for f in dataclasses.fields(CameraEntry))
REQUIRED_CAMERA_KEYS = CAMERA_KEYS[:5]  # name, K, width, height, T_world_cam


def closest_name(name: str, names: Iterable[str], cutoff: float = 0.6) -> str | None:
    """The one of `names` closest to a misspelt `name` (difflib's ratio at least `cutoff`), for a "did you mean"
    hint; None when none is close."""
    close = difflib.get_close_matches(name, list(names), n=1, cutoff=cutoff)
    return close[0] if close else None


def _camera_entry(path: Path, i: int, c) -> CameraEntry:
    """cameras.json's camera `i` as a CameraEntry; SceneFileError naming the camera (its index and name), the key
    and the problem: an unknown key (with the closest known one), a missing one, a size that is no positive
    integer, a matrix of the wrong shape or not numbers."""
    if not isinstance(c, dict):
        raise SceneFileError(path, f"cameras[{i}]: must be an object, got {type(c).__name__}")
    where = f"cameras[{i}]" + (f" ({c['name']})" if isinstance(c.get("name"), str) else "")
    for key in c:
        if key not in CAMERA_KEYS:
            close = closest_name(str(key), CAMERA_KEYS)
            hint = f"; did you mean {close!r}?" if close else f" (known: {', '.join(CAMERA_KEYS)})"
            raise SceneFileError(path, f"{where}.{key}: unknown key{hint}")
    for key in REQUIRED_CAMERA_KEYS:
        if c.get(key) is None:
            raise SceneFileError(path, f"{where}.{key}: missing key" if key not in c else f"{where}.{key}: is null")
    for key in ("width", "height"):
        if not (isinstance(c[key], int) and not isinstance(c[key], bool) and c[key] > 0):
            raise SceneFileError(path, f"{where}.{key}: must be a positive integer, got {c[key]!r}")
    pose = c.get("head_pose")
    if pose is not None and not (isinstance(pose, int) and not isinstance(pose, bool) and pose >= 0):
        raise SceneFileError(path, f"{where}.head_pose: must be an integer >= 0 or null, got {c['head_pose']!r}")
    arrays = {}
    for key, shape in (("K", (3, 3)), ("T_world_cam", (4, 4)), ("distortion", None)):
        if c.get(key) is None:
            continue
        try:
            arrays[key] = np.asarray(c[key], dtype=np.float64)
        except (TypeError, ValueError):
            arrays[key] = None
        a = arrays[key]
        if a is None or (shape is not None and a.shape != shape) or (shape is None and a.ndim != 1):
            want = f"a {shape[0]}x{shape[1]} matrix" if shape else "a list"
            raise SceneFileError(path, f"{where}.{key}: must be {want} of numbers")
    return CameraEntry(
        str(c["name"]),
        arrays["K"],
        c["width"],
        c["height"],
        arrays["T_world_cam"],
        arrays.get("distortion"),
        c.get("role"),
        c.get("head_pose"),
    )


@dataclass(frozen=True)
class SceneFile:
    """A scene folder's cameras.json: the workspace box (m, world frame), the ground-truth grid's voxel size when the
    scene has one, the frame id, the cameras by name (in file order) and the objects (sim scenes)."""

    root: Path
    bounds_min: tuple[float, float, float]
    bounds_max: tuple[float, float, float]
    voxel_size: float | None
    frame_id: str
    cameras: dict[str, CameraEntry]
    objects: tuple[dict, ...] = ()

    @classmethod
    def read(cls, folder: Path | str) -> Self:
        """Parse `folder`/cameras.json; SceneFileError names the file and the problem."""
        root = Path(folder)
        path = root / SCENE_FILE
        try:
            meta = json.loads(path.read_text())
        except FileNotFoundError:
            raise SceneFileError(path, "missing (not a scene folder)") from None
        except json.JSONDecodeError as e:
            raise SceneFileError(path, f"invalid JSON ({e})") from None
        if not isinstance(meta, dict):
            raise SceneFileError(path, f"must hold a JSON object, got {type(meta).__name__}")
        ws = meta.get("workspace")
        if not isinstance(ws, dict):
            raise SceneFileError(path, "workspace: missing, or not an object with bounds_min and bounds_max")
        for key in ("bounds_min", "bounds_max"):
            if key not in ws:
                raise SceneFileError(path, f"workspace.{key}: missing key")
        try:
            bounds_min = tuple(float(v) for v in ws["bounds_min"])
            bounds_max = tuple(float(v) for v in ws["bounds_max"])
            voxel_size = None if ws.get("voxel_size") is None else float(ws["voxel_size"])
        except (TypeError, ValueError) as e:
            raise SceneFileError(
                path, f"workspace: bounds_min, bounds_max and voxel_size must be numbers ({e})"
            ) from None
        if len(bounds_min) != 3 or len(bounds_max) != 3:
            raise SceneFileError(path, "workspace: bounds_min and bounds_max must hold 3 numbers each (x, y, z)")
        cameras: dict[str, CameraEntry] = {}
        for i, c in enumerate(meta.get("cameras", [])):
            entry = _camera_entry(path, i, c)
            if entry.name in cameras:
                raise SceneFileError(path, f"cameras[{i}].name: {entry.name!r} names an earlier camera too")
            cameras[entry.name] = entry
        if not cameras:
            raise SceneFileError(path, "no cameras")
        return cls(
            root,
            bounds_min,
            bounds_max,
            voxel_size,
            str(meta.get("frame_id", "world")),
            cameras,
            tuple(meta.get("objects", [])),
        )

    @property
    def path(self) -> Path:
        return self.root / SCENE_FILE

    def find(self, role: str, head_pose: int | None = None) -> list[str]:
        """Camera names with `role` (eye_left, eye_right, head_rgbd, static_rgbd), optionally at `head_pose`."""
        return find_cameras(self.cameras, role, head_pose)

    def entry(self, name: str) -> CameraEntry:
        """The camera `name`; KeyError naming the file and the cameras it has otherwise."""
        try:
            return self.cameras[name]
        except KeyError:
            raise KeyError(f"{self.path}: no camera {name!r}; it has {sorted(self.cameras)}") from None
