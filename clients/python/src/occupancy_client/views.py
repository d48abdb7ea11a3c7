"""Posed source views (and depth-render cameras) as the service takes them.

A `View` is an encoded image (PNG or JPEG bytes, sent as-is) plus its pinhole camera: ``K`` (3, 3), ``width``,
``height``, optional OpenCV distortion ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])`` and exactly one pose, given by
keyword: ``T_world_cam`` (camera -> world, ``p_world = T_world_cam @ p_cam``) or its inverse ``T_cam_world``
(the "extrinsic" of COLMAP / Open3D). Camera axes are OpenCV's optical frame: x right, y down, z forward.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occupancy_client.encoding import encode_jpeg, encode_png, image_info
from occupancy_client.geometry import pose_from_opencv
from occupancy_client.protocol import SceneFile, invert_pose


def _matrix(value, shape: tuple[int, int], name: str) -> np.ndarray:
    m = np.asarray(value, dtype=np.float64)
    if m.shape != shape:
        raise ValueError(f"{name} must be a {shape[0]}x{shape[1]} matrix, got shape {list(m.shape)}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name} contains non-finite values")
    return m


def _one_pose(T_world_cam, T_cam_world) -> tuple[np.ndarray | None, np.ndarray | None]:
    if (T_world_cam is None) == (T_cam_world is None):
        which = "both" if T_world_cam is not None else "neither"
        raise ValueError(f"give exactly one of T_world_cam= or T_cam_world= (keyword), got {which}")
    if T_world_cam is not None:
        return _matrix(T_world_cam, (4, 4), "T_world_cam"), None
    return None, _matrix(T_cam_world, (4, 4), "T_cam_world")


@dataclass(frozen=True, kw_only=True, eq=False)
class Camera:
    """A pinhole camera to render depth from (``outputs.depth``); the same fields as a view, without the image.

    :param rgb: also ask for the rendered colour of the changed scene content.
    """

    K: np.ndarray
    width: int
    height: int
    T_world_cam: np.ndarray | None = None
    T_cam_world: np.ndarray | None = None
    distortion: np.ndarray | None = None
    rgb: bool = False
    name: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "K", _matrix(self.K, (3, 3), "K"))
        wc, cw = _one_pose(self.T_world_cam, self.T_cam_world)
        object.__setattr__(self, "T_world_cam", wc)
        object.__setattr__(self, "T_cam_world", cw)
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or int(v) != v or int(v) <= 0:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
            object.__setattr__(self, name, int(v))
        if self.distortion is not None:
            d = np.asarray(self.distortion, dtype=np.float64).reshape(-1)
            if len(d) not in (4, 5, 8):
                raise ValueError(f"distortion must hold 4, 5 or 8 OpenCV coefficients, got {len(d)}")
            object.__setattr__(self, "distortion", d)

    @property
    def pose_world_cam(self) -> np.ndarray:
        """T_world_cam (4, 4), whichever of the two poses was given."""
        return self.T_world_cam if self.T_world_cam is not None else invert_pose(self.T_cam_world)

    def camera_fields(self) -> dict:
        """The JSON fields shared by views and depth cameras."""
        out = {"K": self.K.tolist(), "width": self.width, "height": self.height}
        if self.T_world_cam is not None:
            out["T_world_cam"] = self.T_world_cam.tolist()
        else:
            out["T_cam_world"] = self.T_cam_world.tolist()
        if self.distortion is not None:
            out["distortion"] = self.distortion.tolist()
        return out

    def depth_fields(self) -> dict:
        out = self.camera_fields()
        if self.rgb:
            out["rgb"] = True
        return out


@dataclass(frozen=True, kw_only=True, eq=False)
class View(Camera):
    """A posed source image. Build it with one of the constructors; `image` holds PNG or JPEG bytes.

    ``View.from_array(rgb, K, T_world_cam=T)``, ``View.from_file(path, K, T_cam_world=T)``,
    ``View.from_scene(folder, "eye_left_07")``, ``View.from_opencv(image, K, dist, rvec, tvec)``.
    """

    image: bytes
    media_type: str = ""

    def __post_init__(self):
        super().__post_init__()
        if not isinstance(self.image, bytes | bytearray) or not self.image:
            raise ValueError("image must be non-empty PNG or JPEG bytes (use View.from_array for numpy images)")
        media, w, h = image_info(bytes(self.image))
        if (w, h) != (self.width, self.height):
            raise ValueError(f"the image is {w}x{h} but the view declares width={self.width}, height={self.height}")
        object.__setattr__(self, "image", bytes(self.image))
        object.__setattr__(self, "media_type", media)

    # ---- constructors

    @classmethod
    def from_bytes(
        cls, data: bytes, K, *, T_world_cam=None, T_cam_world=None, distortion=None, name: str | None = None
    ) -> View:
        """PNG/JPEG bytes, sent as they are; width and height are read from the image header."""
        _, w, h = image_info(bytes(data))
        return cls(
            image=bytes(data),
            K=K,
            width=w,
            height=h,
            T_world_cam=T_world_cam,
            T_cam_world=T_cam_world,
            distortion=distortion,
            name=name,
        )

    @classmethod
    def from_file(
        cls, path, K, *, T_world_cam=None, T_cam_world=None, distortion=None, name: str | None = None
    ) -> View:
        """A PNG or JPEG file, sent byte for byte (no re-encoding)."""
        path = Path(path)
        return cls.from_bytes(
            path.read_bytes(),
            K,
            T_world_cam=T_world_cam,
            T_cam_world=T_cam_world,
            distortion=distortion,
            name=name or path.stem,
        )

    @classmethod
    def from_array(
        cls,
        rgb: np.ndarray,
        K,
        *,
        T_world_cam=None,
        T_cam_world=None,
        distortion=None,
        format: str = "png",
        quality: int = 90,
        bgr: bool = False,
        name: str | None = None,
    ) -> View:
        """An RGB image (H, W, 3) uint8 (``bgr=True`` for arrays from ``cv2.imread``), encoded as PNG (lossless,
        no extra dependency) or JPEG at `quality` (smaller; needs Pillow)."""
        a = np.asarray(rgb)
        if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
            raise ValueError(f"image must be RGB uint8 (H, W, 3), got {a.dtype} {list(a.shape)}")
        if bgr:
            a = a[..., ::-1]
        if format == "png":
            data = encode_png(a)
        elif format in ("jpeg", "jpg"):
            data = encode_jpeg(a, quality)
        else:
            raise ValueError(f"format must be 'png' or 'jpeg', got {format!r}")
        return cls(
            image=data,
            K=K,
            width=a.shape[1],
            height=a.shape[0],
            T_world_cam=T_world_cam,
            T_cam_world=T_cam_world,
            distortion=distortion,
            name=name,
        )

    @classmethod
    def from_opencv(
        cls,
        image,
        K,
        dist,
        rvec,
        tvec,
        *,
        bgr: bool = False,
        format: str = "png",
        quality: int = 90,
        name: str | None = None,
    ) -> View:
        """A view from OpenCV calibration results.

        :param image: RGB array (H, W, 3) uint8 (``bgr=True`` if it came from ``cv2.imread``), or a file path, or
            PNG/JPEG bytes.
        :param K: camera matrix (3, 3); `dist`: OpenCV distortion coefficients or None.
        :param rvec, tvec: OpenCV's world -> camera extrinsics, ``x_cam = R(rvec) @ x_world + tvec`` (what
            ``cv2.solvePnP`` / ``cv2.calibrateCamera`` return). They are sent as ``T_cam_world``; the rotation
            vector is converted with Rodrigues' formula in numpy (no cv2 needed).
        """
        T_cam_world = pose_from_opencv(rvec, tvec)
        dist = None if dist is None or np.size(dist) == 0 else np.asarray(dist, dtype=np.float64).reshape(-1)
        if isinstance(image, bytes | bytearray):
            return cls.from_bytes(image, K, T_cam_world=T_cam_world, distortion=dist, name=name)
        if isinstance(image, str | Path):
            return cls.from_file(image, K, T_cam_world=T_cam_world, distortion=dist, name=name)
        return cls.from_array(
            image, K, T_cam_world=T_cam_world, distortion=dist, bgr=bgr, format=format, quality=quality, name=name
        )

    @classmethod
    def from_scene(cls, folder, camera_name: str) -> View:
        """Camera `camera_name` of a scene folder in the project's data format (cameras.json + rgb/<camera>.png)."""
        return views_from_scene(folder, [camera_name])[0]

    def __repr__(self) -> str:
        pose = "T_world_cam" if self.T_world_cam is not None else "T_cam_world"
        return (
            f"View(name={self.name!r}, {self.width}x{self.height}, {self.media_type}, {len(self.image)} bytes, "
            f"{pose}, centre={np.round(self.pose_world_cam[:3, 3], 3).tolist()})"
        )


# ---------------------------------------------------------------- scene folders


@dataclass(frozen=True)
class SceneInfo(SceneFile):
    """What a scene folder's cameras.json says (`occupancy_client.protocol.SceneFile`): the workspace box and the
    camera entries, by name."""

    def camera(self, name: str, rgb: bool = False) -> Camera:
        """The camera `name` as a depth-render camera (no image)."""
        return Camera(**self.camera_fields(name), rgb=rgb)

    def camera_fields(self, name: str) -> dict:
        """The keyword fields of `Camera` and `View` for camera `name`: K, size, pose, distortion and name."""
        c = self.entry(name)
        return {
            "K": c.K,
            "width": c.width,
            "height": c.height,
            "T_world_cam": c.T_world_cam,
            "distortion": c.distortion,
            "name": name,
        }


def read_scene(folder) -> SceneInfo:
    """Parse a scene folder's cameras.json (the project's data format); ValueError names the file and problem."""
    return SceneInfo.read(folder)


def views_from_scene(folder, names: Sequence[str] | str | None = None) -> list[View]:
    """Source views of a scene folder: cameras `names` (default: eye_left_07 and eye_right_07 when present, else
    every eye camera of the first head pose), their rgb/<camera>.png bytes sent as they are."""
    scene = read_scene(folder)
    names = default_cameras(scene) if names is None else ([names] if isinstance(names, str) else list(names))
    out = []
    for name in names:
        fields = scene.camera_fields(name)
        path = scene.root / "rgb" / f"{name}.png"
        if not path.exists():
            raise ValueError(f"{path}: missing")
        try:
            out.append(View(image=path.read_bytes(), **fields))
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
    return out


def default_cameras(scene: SceneInfo) -> list[str]:
    preferred = [n for n in ("eye_left_07", "eye_right_07") if n in scene.cameras]
    if preferred:
        return preferred
    eyes = [n for n, c in scene.cameras.items() if str(c.role or "").startswith("eye_")]
    if eyes:
        first = scene.cameras[eyes[0]].head_pose
        return [n for n in eyes if scene.cameras[n].head_pose == first]
    return [next(iter(scene.cameras))]
