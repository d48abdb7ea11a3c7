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


def contact_sheet(views: dict[str, tuple[np.ndarray, np.ndarray]], labels: np.ndarray, meta: dict) -> np.ndarray:
    """Source views (left eye right/mid/left head pose, right eye mid), targets (head_rgbd mid, static_0) with
    their depth, and the ground-truth top-down label projection, as one RGB image."""
    mid = len({c["head_pose"] for c in meta["cameras"] if c["head_pose"] is not None}) // 2
    last = 2 * mid
    tiles = []
    for name in ("eye_left_00", f"eye_left_{mid:02d}", f"eye_left_{last:02d}", f"eye_right_{mid:02d}"):
        tiles.append((name, views[name][0]))
    for name in (f"head_rgbd_{mid:02d}", "static_0"):
        tiles.append((name, views[name][0]))
    for name in (f"head_rgbd_{mid:02d}", "static_0"):
        tiles.append((f"{name} depth", colorize_depth(views[name][1])))
    tiles.append(("GT top-down (far side up)", label_topdown(labels)))
    for name in ("static_1", "static_2"):
        tiles.append((name, views[name][0]))
    tiles.append(("static_2 depth", colorize_depth(views["static_2"][1])))
    imgs = []
    for title, img in tiles:
        t = _fit(img)
        (tw, th), _ = cv2.getTextSize(title, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        t[: th + 8, : tw + 8] //= 3  # darken behind the title
        cv2.putText(t, title, (4, th + 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        imgs.append(t)
    rows = [np.concatenate(imgs[i : i + 4], axis=1) for i in range(0, len(imgs), 4)]
    return np.concatenate(rows, axis=0)
