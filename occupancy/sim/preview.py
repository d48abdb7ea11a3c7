"""Contact sheets for eyeballing generated scenes (`occupancy simulate --preview`)."""

from __future__ import annotations

import cv2
import numpy as np

TILE = (320, 180)  # (width, height) of one tile


def _fit(img: np.ndarray) -> np.ndarray:
    """Letterbox an RGB image into a TILE."""
    w, h = TILE
    s = min(w / img.shape[1], h / img.shape[0])
    rw, rh = int(round(img.shape[1] * s)), int(round(img.shape[0] * s))
    out = np.zeros((h, w, 3), np.uint8)
    y0, x0 = (h - rh) // 2, (w - rw) // 2
    out[y0 : y0 + rh, x0 : x0 + rw] = cv2.resize(img, (rw, rh), interpolation=cv2.INTER_AREA)
    return out


def colorize_depth(depth: np.ndarray, lo: float = 0.3, hi: float = 1.6) -> np.ndarray:
    """z-depth (H, W) metres -> RGB (H, W, 3) uint8 (turbo), invalid black."""
    t = np.clip((np.nan_to_num(depth, nan=hi) - lo) / (hi - lo), 0, 1)
    rgb = cv2.cvtColor(cv2.applyColorMap((t * 255).astype(np.uint8), cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[~np.isfinite(depth)] = 0
    return rgb


def label_topdown(labels: np.ndarray) -> np.ndarray:
    """Top-down view of a label grid (nx, ny, nz): colour of the highest occupied voxel, brightness = height.

    Image rows run along -x (far side of the table at the top), columns along -y (robot's right on the right),
    i.e. the view of someone standing behind the robot looking down."""
    nz = labels.shape[2]
    occ = labels > 0
    top = np.where(occ.any(2), nz - 1 - np.argmax(occ[:, :, ::-1], axis=2), -1)
    lab = np.take_along_axis(labels, np.clip(top, 0, nz - 1)[..., None], axis=2)[..., 0]
    rng = np.random.default_rng(1)
    palette = rng.integers(60, 256, (256, 3)).astype(np.float32)
    palette[0] = 40
    img = palette[lab] * (0.4 + 0.6 * (top[..., None] + 1) / nz)
    img[top < 0] = 40
    img = img[::-1, ::-1]  # rows: x descending; cols: y descending
    return np.clip(img, 0, 255).astype(np.uint8)


def sheet_cameras(cameras: list[dict]) -> tuple[list[str], list[str]]:
    """The cameras a contact sheet shows, from cameras.json's `cameras` entries: the colour views (the left eye at
    the first, middle and last head poses, the right eye at the middle one) and the cameras shown beside their depth
    (the head RGB-D camera at the middle pose, every static camera). Cameras a rig lacks are left out."""
    name_of = {(c["role"], c["head_pose"]): c["name"] for c in cameras}
    poses = sorted({c["head_pose"] for c in cameras if c["head_pose"] is not None})
    mid = poses[len(poses) // 2] if poses else None
    eye_keys = [("eye_left", p) for p in dict.fromkeys(poses[:1] + [mid] + poses[-1:]) if p is not None]
    colour = [name_of.get(key) for key in [*eye_keys, ("eye_right", mid)]]
    with_depth = [name_of.get(("head_rgbd", mid)), *(c["name"] for c in cameras if c["role"] == "static_rgbd")]
    return [n for n in colour if n is not None], [n for n in with_depth if n is not None]


def contact_sheet(views: dict[str, tuple[np.ndarray, np.ndarray]], labels: np.ndarray, meta: dict) -> np.ndarray:
    """The scene at a glance, as one RGB image of tiles in rows of 4: `sheet_cameras`, each depth camera beside its
    depth, then the ground-truth top-down label projection. views: camera name -> (RGB (H, W, 3) uint8, z-depth
    (H, W) m); meta: the scene's cameras.json content."""
    colour, with_depth = sheet_cameras(meta["cameras"])
    tiles = [(name, views[name][0]) for name in colour]
    for name in with_depth:
        tiles += [(name, views[name][0]), (f"{name} depth", colorize_depth(views[name][1]))]
    tiles.append(("GT top-down (far side up)", label_topdown(labels)))
    imgs = []
    for title, img in tiles:
        t = _fit(img)
        (tw, th), _ = cv2.getTextSize(title, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        t[: th + 8, : tw + 8] //= 3  # darken behind the title
        cv2.putText(t, title, (4, th + 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        imgs.append(t)
    imgs += [np.zeros_like(imgs[0])] * (-len(imgs) % 4)
    rows = [np.concatenate(imgs[i : i + 4], axis=1) for i in range(0, len(imgs), 4)]
    return np.concatenate(rows, axis=0)
