"""The on-disk scene and dataset format (docs/data_format.md).

A scene folder holds:
    cameras.json             workspace box, cameras (name, role, head_pose, K, width, height, T_world_cam, distortion)
    rgb/<camera>.png         8-bit RGB
    empty/<camera>.png       the same camera's empty-scene image
    depth/<camera>.png       16-bit z-depth in millimetres, 0 = invalid (required for *_rgbd roles)
    seg/<camera>.png         optional 8-bit object labels (0 background, k = objects[k-1])
    occupancy.npz            optional (sim): ground-truth `labels` (nx, ny, nz) uint8, `origin`, `voxel_size`
A dataset folder holds scene folders plus split.json {"train": [...], "eval": [...]}.

Loading validates every file and raises `DataError` naming the file and the problem. cameras.json is parsed by the
protocol's `SceneFile` (`occupancy_client.protocol`), which the client reads scene folders with too.
"""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from occupancy.camera import Camera, CameraError, pose_error
from occupancy.grid import GridError, WorkspaceGrid
from occupancy.images import is_grey
from occupancy_client.protocol import SCENE_FILE, SceneFile, SceneFileError, find_cameras

ROLES = ("eye_left", "eye_right", "head_rgbd", "static_rgbd")
RGBD_ROLES = ("head_rgbd", "static_rgbd")
# The evaluation's source settings: (role, head pose) of each source view. Training (train.eval_setting_shares),
# the int8 calibration and the figures draw on these three.
EVAL_SOURCE_SETTINGS = {
    "left_mid": (("eye_left", "mid"),),
    "stereo_mid": (("eye_left", "mid"), ("eye_right", "mid")),
    "left_lmr": (("eye_left", "left"), ("eye_left", "mid"), ("eye_left", "right")),
}
# The evaluation's per-scene settings (`occupancy eval` only), built from each scene's own cameras, so scenes of
# any rig (any number of head poses, any number of static cameras) have them:
LEFT_VIEW_COUNTS = (1, 2, 3, 5, 8)
POSE_ERROR_M = 0.002  # left_lmr_pose_error: every source pose off by exactly 2 mm and 0.3 degrees
POSE_ERROR_DEG = 0.3
POSE_ERROR_SEED = 33
EVAL_VIEW_SETTINGS = {
    "left_n1": "the left eye at the scene's mid head pose (num_poses // 2)",
    **{
        f"left_n{n}": f"the left eye at {n} head poses evenly spaced over the scene's 0..num_poses-1, both ends "
        f"included (every pose where the scene has fewer than {n})"
        for n in LEFT_VIEW_COUNTS
        if n > 1
    },
    "static_only": "the colour images of all static cameras; scored at the head RGB-D target only (the static "
    "cameras are the sources, so they are not targets)",
    "left_lmr_pose_error": f"left_lmr with every source pose off by exactly {1000 * POSE_ERROR_M:g} mm and "
    f"{POSE_ERROR_DEG:g} degrees in a random direction (seeded per scene and view); occlusion and targets from the "
    "true poses",
}
EVAL_SETTINGS = (*EVAL_SOURCE_SETTINGS, *EVAL_VIEW_SETTINGS)
TRAIN_SETTINGS = (*EVAL_SOURCE_SETTINGS, *(s for s in EVAL_VIEW_SETTINGS if s != "left_lmr_pose_error"))
EVAL_SETTING_PRESETS = {"views": (*(f"left_n{n}" for n in LEFT_VIEW_COUNTS), "static_only", "left_lmr_pose_error")}


class DataError(ValueError):
    """A broken scene or dataset file; the message starts with the file's path."""

    def __init__(self, path: Path | str, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


class SettingUnavailable(DataError):
    """A scene without the cameras a source setting reads (a recorded rig without a right eye, say)."""


@dataclass(frozen=True)
class SceneCamera:
    camera: Camera
    role: str
    head_pose: int | None

    @property
    def name(self) -> str:
        return self.camera.name


def read_rgb(path: Path) -> np.ndarray:
    """8-bit RGB image (H, W, 3) uint8."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)  # as the service decodes it
    if img is None:
        raise DataError(path, "missing or not a decodable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb[..., :3]), cv2.COLOR_RGB2BGR))


def read_depth(path: Path) -> np.ndarray:
    """z-depth (H, W) float32 metres from a 16-bit millimetre PNG; 0 -> NaN."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DataError(path, "missing or not a decodable image")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise DataError(path, f"depth must be a single-channel 16-bit PNG, got {raw.dtype} with shape {raw.shape}")
    depth = raw.astype(np.float32) / 1000.0
    depth[raw == 0] = np.nan
    return depth


def write_depth(path: Path, depth_m: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    mm = np.where(np.isfinite(depth_m), np.round(depth_m * 1000.0), 0)
    cv2.imwrite(str(path), np.clip(mm, 0, 65535).astype(np.uint16))


def write_labels(path: Path, labels: np.ndarray) -> None:
    """8-bit single-channel label image (H, W) (0 background, k = object k), as read by `read_labels`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.ascontiguousarray(labels, dtype=np.uint8))


def read_labels(path: Path) -> np.ndarray:
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise DataError(path, "missing or not a single-channel label PNG")
    return raw


@dataclass
class Scene:
    """One scene folder. Images are read lazily and cached."""

    root: Path
    grid: WorkspaceGrid
    cameras: dict[str, SceneCamera]
    objects: list[dict] = field(default_factory=list)
    _cache: dict = field(default_factory=dict, repr=False)

    @classmethod
    def load(cls, root: Path | str, check_images: bool = True) -> Scene:
        """Parse cameras.json and validate every referenced file (sizes, dtypes); raises DataError."""
        root = Path(root)
        try:
            meta = SceneFile.read(root)
        except SceneFileError as e:
            raise DataError(e.path, e.problem) from None
        try:
            grid = WorkspaceGrid(meta.bounds_min, meta.bounds_max, 0.01 if meta.voxel_size is None else meta.voxel_size)
        except GridError as e:
            raise DataError(meta.path, f"bad 'workspace' entry ({e})") from None
        cameras: dict[str, SceneCamera] = {}
        for i, c in enumerate(meta.cameras.values()):
            where = f"cameras[{i}]"
            try:
                cam = Camera(c.K, c.width, c.height, c.T_world_cam, c.distortion, c.name)
            except CameraError as e:
                raise DataError(meta.path, f"{where}.{e}") from None
            except (TypeError, ValueError) as e:
                raise DataError(meta.path, f"{where}: malformed camera entry ({e})") from None
            where = f"{where} ({c.name})"
            if c.role not in ROLES:
                raise DataError(meta.path, f"{where}.role: {c.role!r} is not one of {ROLES}")
            if c.role == "static_rgbd" and c.head_pose is not None:
                raise DataError(meta.path, f"{where}.head_pose: a static_rgbd camera has none, got {c.head_pose}")
            if c.role != "static_rgbd" and c.head_pose is None:
                raise DataError(meta.path, f"{where}.head_pose: missing; a {c.role} camera needs its head pose index")
            cameras[c.name] = SceneCamera(cam, c.role, c.head_pose)
        scene = cls(root, grid, cameras, list(meta.objects))
        if check_images:
            scene.validate_files()
        return scene

    def validate_files(self) -> None:
        for name, sc in self.cameras.items():
            expected = (sc.camera.height, sc.camera.width)
            paths = [self.root / "rgb" / f"{name}.png", self.root / "empty" / f"{name}.png"]
            if sc.role in RGBD_ROLES:
                paths.append(self.root / "depth" / f"{name}.png")
            for p in paths:
                if not p.exists():
                    raise DataError(p, "missing")
                img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                if img is None:
                    raise DataError(p, "not a decodable image")
                if img.shape[:2] != expected:
                    raise DataError(
                        p,
                        f"image is {img.shape[1]}x{img.shape[0]}, cameras.json says {expected[1]}x{expected[0]}",
                    )
                if p.parent.name == "depth" and (img.dtype != np.uint16 or img.ndim != 2):
                    raise DataError(p, f"depth must be a single-channel 16-bit PNG (mm), got {img.dtype} {img.shape}")
                if p.parent.name != "depth" and (img.ndim != 3 or is_grey(p.read_bytes())):
                    raise DataError(p, "must be a colour image (RGB), got a grey one: the model reads colour")
        occ = self.root / "occupancy.npz"
        if occ.exists():
            try:
                with np.load(occ) as z:
                    labels = z["labels"]
            except Exception as e:  # noqa: BLE001 - any unreadable npz is a data error
                raise DataError(occ, f"unreadable ({e})") from None
            if labels.ndim != 3:
                raise DataError(occ, f"labels must be 3-D, got shape {labels.shape}")

    def _cached(self, key, loader):
        if key not in self._cache:
            self._cache[key] = loader()
        return self._cache[key]

    def rgb(self, name: str) -> np.ndarray:
        return self._cached(("rgb", name), lambda: read_rgb(self.root / "rgb" / f"{name}.png"))

    def empty(self, name: str) -> np.ndarray:
        return self._cached(("empty", name), lambda: read_rgb(self.root / "empty" / f"{name}.png"))

    def depth(self, name: str) -> np.ndarray:
        return self._cached(("depth", name), lambda: read_depth(self.root / "depth" / f"{name}.png"))

    def has_depth(self, name: str) -> bool:
        """Whether camera `name` has a depth image (every camera of a simulated scene; the RGB-D ones of a recorded
        scene)."""
        return (self.root / "depth" / f"{name}.png").exists()

    def seg(self, name: str) -> np.ndarray:
        return self._cached(("seg", name), lambda: read_labels(self.root / "seg" / f"{name}.png"))

    def camera(self, name: str) -> Camera:
        return self.cameras[name].camera

    def find(self, role: str, head_pose: int | None = None) -> list[str]:
        """Camera names with `role` (and `head_pose` when given), in file order."""
        return find_cameras(self.cameras, role, head_pose)

    @cached_property
    def num_head_poses(self) -> int:
        poses = [c.head_pose for c in self.cameras.values() if c.head_pose is not None]
        return max(poses) + 1 if poses else 0

    @property
    def has_ground_truth(self) -> bool:
        """Whether the scene carries its 3-D ground truth (occupancy.npz: simulated scenes; recorded ones do not)."""
        return (self.root / "occupancy.npz").exists()

    def gt_labels(self) -> tuple[np.ndarray, WorkspaceGrid]:
        """Ground-truth object labels (nx, ny, nz) uint8 (0 free) and their grid."""
        path = self.root / "occupancy.npz"
        if not path.exists():
            raise DataError(path, "missing (only simulated scenes carry ground truth)")
        with np.load(path) as z:
            labels = z["labels"]
            origin = z["origin"]
            size = float(z["voxel_size"])
        grid = WorkspaceGrid(tuple(origin), tuple(origin + np.asarray(labels.shape) * size), size)
        return labels, grid


def load_split(root: Path | str) -> dict[str, list[str]]:
    path = Path(root) / "split.json"
    try:
        split = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(path, "missing") from None
    except json.JSONDecodeError as e:
        raise DataError(path, f"invalid JSON ({e})") from None
    for key, names in split.items():
        for n in names:
            if not (Path(root) / n / SCENE_FILE).exists():
                raise DataError(Path(root) / n, f"listed in split.json[{key!r}] but has no cameras.json")
    return split


def dataset_origin(root: Path | str) -> tuple[str | None, int | None]:
    """(rig family file, seed) of a simulated dataset, from its dataset.json (`occupancy simulate`): the file its
    scenes' rigs were drawn from (None: one rig for every scene) and the seed of its scenes. Datasets of the
    default and the held-out family with the same seed hold the same objects, layouts and head placements
    (`family.draw_rig` draws alike from both). (None, None) without a readable dataset.json (recorded)."""
    try:
        summary = json.loads((Path(root) / "dataset.json").read_text())
    except (OSError, ValueError):  # unreadable, not UTF-8, not JSON
        return None, None
    if not isinstance(summary, dict):
        return None, None
    family, seed = summary.get("rig_family_file"), summary.get("seed")
    return (str(family) if family else None), (seed if type(seed) is int else None)


def load_dataset(root: Path | str, split: str, limit: int | None = None, check_images: bool = True) -> list[Scene]:
    """Scenes of `split` ("train" / "eval", or "all": every listed scene), the first `limit` if given, validated."""
    splits = load_split(root)
    names = [n for key in splits for n in splits[key]] if split == "all" else splits.get(split)
    if names is None:
        raise DataError(Path(root) / "split.json", f"has no split {split!r}")
    names = names if limit is None else names[:limit]
    return [Scene.load(Path(root) / n, check_images=check_images) for n in names]


def head_pose_index(scene: Scene, which: str) -> int:
    """'right' -> 0, 'mid' -> middle, 'left' -> last head pose (the head pans right to left)."""
    n = scene.num_head_poses
    return {"right": 0, "mid": n // 2, "left": n - 1}[which]


def expand_settings(names: list[str]) -> list[str]:
    """Setting names with presets (`EVAL_SETTING_PRESETS`) replaced by their settings, each setting once, in order;
    raises KeyError naming an unknown one."""
    out: list[str] = []
    for name in names:
        for setting in EVAL_SETTING_PRESETS.get(name, (name,)):
            if setting not in EVAL_SETTINGS:
                raise KeyError(
                    f"unknown source setting {setting!r}; one of {list(EVAL_SETTINGS)} or a preset "
                    f"{list(EVAL_SETTING_PRESETS)}"
                )
            if setting not in out:
                out.append(setting)
    return out


def evenly_spaced_poses(num_poses: int, count: int) -> list[int]:
    """`count` head pose indices evenly spaced over 0..num_poses-1, ascending: 1 -> the mid pose (num_poses // 2,
    as `head_pose_index`); 2 or more -> both end poses and the rest at i * (num_poses - 1) / (count - 1) rounded half
    up (3 -> the right, mid and left poses of left_lmr); every pose when there are no more than `count`."""
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    if num_poses <= count:
        return list(range(num_poses))
    if count == 1:
        return [num_poses // 2]
    return [(2 * i * (num_poses - 1) + count - 1) // (2 * (count - 1)) for i in range(count)]


def setting_view_count(setting: str) -> int | None:
    """N of a left_nN setting (the head poses it asks for), None for the others."""
    if setting.startswith("left_n") and setting in EVAL_VIEW_SETTINGS:
        return int(setting.removeprefix("left_n"))
    return None


def trained_view_count(train_options: dict, max_views: int) -> int:
    """The most source views a training step of a train config (`TrainingConfig.to_dict()["train"]`) gives:
    max_source_views, or an evaluation setting's among its eval_setting_shares with more (static_only, every static
    camera of a scene, and settings of no fixed count: max_views); at most served_views where the config has it (a
    step keeps that many, configs before it: every view)."""
    counts = [int(train_options["max_source_views"])]
    for setting, share in train_options.get("eval_setting_shares", {}).items():
        if share > 0:
            fixed = (
                len(EVAL_SOURCE_SETTINGS[setting]) if setting in EVAL_SOURCE_SETTINGS else setting_view_count(setting)
            )
            counts.append(max_views if fixed is None else fixed)
    most = min(max(counts), max_views)
    served = int(train_options.get("served_views", 0))
    return min(most, served) if served else most


def setting_cameras(scene: Scene, setting: str) -> list[str]:
    """Camera names of one of the evaluation's source settings (`EVAL_SETTINGS`), from this scene's own cameras;
    SettingUnavailable where the scene lacks one of them."""

    def one(role: str, pose: int) -> str:
        found = scene.find(role, pose)
        if not found:
            raise SettingUnavailable(
                scene.root / "cameras.json", f"has no {role} camera at head pose {pose}, which {setting} reads"
            )
        return found[0]

    if setting in EVAL_SOURCE_SETTINGS:
        return [one(role, head_pose_index(scene, pose)) for role, pose in EVAL_SOURCE_SETTINGS[setting]]
    count = setting_view_count(setting)
    if count is not None:
        # from the left-most pose (the last) to the right, as left_lmr: left_n3 is left_lmr in the same order
        return [one("eye_left", p) for p in reversed(evenly_spaced_poses(scene.num_head_poses, count))]
    if setting == "static_only":
        if not scene.find("static_rgbd"):
            raise SettingUnavailable(scene.root / "cameras.json", "has no static_rgbd camera, which static_only reads")
        return scene.find("static_rgbd")
    if setting == "left_lmr_pose_error":
        return setting_cameras(scene, "left_lmr")
    raise KeyError(setting)


def source_pose_error(scene: Scene, name: str) -> np.ndarray:
    """The rigid error (4, 4) of source view `name` of `scene` in left_lmr_pose_error: exactly POSE_ERROR_M and
    POSE_ERROR_DEG about a random axis and direction (`camera.pose_error`), from an RNG seeded by the scene folder's
    name and the view's name, so every run and every predictor sees the same error."""
    seed = [POSE_ERROR_SEED, zlib.crc32(scene.root.name.encode()), zlib.crc32(name.encode())]
    return pose_error(np.random.default_rng(seed), POSE_ERROR_M, POSE_ERROR_DEG)


def setting_source_cameras(scene: Scene, setting: str) -> list[Camera]:
    """The cameras a predictor is given for `setting_cameras(scene, setting)`: the scene's own, or in
    left_lmr_pose_error each one perturbed by `source_pose_error` (its image stays the same)."""
    names = setting_cameras(scene, setting)
    if setting == "left_lmr_pose_error":
        return [scene.camera(n).perturbed(source_pose_error(scene, n)) for n in names]
    return [scene.camera(n) for n in names]
