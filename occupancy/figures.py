"""Figures like the paper's Fig. 3 and 4: source views, target RGB, rendering, predicted depth, occupancy vs GT."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from occupancy.data import Scene
from occupancy.evaluate import ModelPredictor, target_cameras
from occupancy.grid import WorkspaceGrid
from occupancy.render import march_alpha_grid

TILE_W, TILE_H = 320, 240


def _tile(img: np.ndarray, label: str) -> np.ndarray:
    img = cv2.resize(img, (TILE_W, int(round(img.shape[0] * TILE_W / img.shape[1]))))
    out = np.zeros((TILE_H, TILE_W, 3), np.uint8)
    h = min(img.shape[0], TILE_H)
    out[:h] = img[:h]
    (w, h), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
    out[: h + 8, : w + 8] = 0
    cv2.putText(out, label, (4, h + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def colorize_depth(depth_m: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """z-depth (H, W) -> RGB uint8 (turbo colormap), black where NaN."""
    x = np.clip((np.nan_to_num(depth_m, nan=hi) - lo) / (hi - lo), 0, 1)
    rgb = cv2.cvtColor(cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[~np.isfinite(depth_m)] = 0
    return rgb


def occupancy_projections(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Top-down (x up, y left) and side (z up) max projections; GT red, prediction green, both yellow."""

    def proj(axis, flip):
        p, g = pred.any(axis), gt.any(axis)
        img = np.zeros((*p.shape, 3), np.uint8)
        img[..., 0] = 255 * g
        img[..., 1] = 255 * p
        img = np.rot90(img, 1) if flip else img
        return np.ascontiguousarray(img)

    top = proj(2, True)[:, ::-1]  # rows: x far at top, columns: y left of the robot on the left
    side = np.ascontiguousarray(
        np.rot90(
            pred.any(1)[..., None] * np.array([0, 255, 0], np.uint8)
            + gt.any(1)[..., None] * np.array([255, 0, 0], np.uint8),
            1,
        )
    )
    scale = 4
    top = cv2.resize(top, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    side = cv2.resize(side.astype(np.uint8), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    return top, side


def scene_figure(
    predictor: ModelPredictor, scene: Scene, sources: list[str], metric_grid: WorkspaceGrid, out: Path
) -> Path:
    """Write one figure PNG for `scene` with `sources` as input."""
    pred = predictor.predict(scene, sources, metric_grid)
    target = target_cameras(scene)[-1]
    cam = scene.camera(target)
    origins, dirs, z_scale = cam.rays()
    t_hit, _, _ = march_alpha_grid(
        pred.alpha, pred.grid, origins, dirs, predictor.net.config.sample_spacing, pred.exact_alpha
    )
    depth = (t_hit.numpy() * z_scale).reshape(cam.height, cam.width)
    bg = torch.from_numpy(scene.empty(target).reshape(-1, 3)).float() / 255.0
    rendering = (pred.render_rgb(cam, cam.pixel_grid(), bg).reshape(cam.height, cam.width, 3) * 255).clip(0, 255)
    sensor = scene.depth(target)
    lo, hi = np.nanmin(sensor), np.nanmax(sensor)
    labels, _ = scene.gt_labels()
    top, side = occupancy_projections(pred.occupied, labels > 0)
    row1 = [_tile(scene.rgb(n), f"source {n}") for n in sources]
    row1 += [np.zeros((TILE_H, TILE_W, 3), np.uint8)] * (4 - len(row1))
    row2 = [
        _tile(scene.rgb(target), f"target {target}"),
        _tile(rendering.astype(np.uint8), "rendering"),
        _tile(colorize_depth(depth, lo, hi), "predicted depth"),
        _tile(colorize_depth(sensor, lo, hi), "sensor depth"),
    ]
    row3 = [_tile(top, "top view: GT red, pred green"), _tile(side, "side view (x-z)")]
    row3 += [np.zeros((TILE_H, TILE_W, 3), np.uint8)] * 2
    sheet = np.concatenate([np.concatenate(r, 1) for r in (row1[:4], row2, row3)], 0)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return out


def write_figures(model_path: str, data: str, split: str, count: int, out: Path) -> list[Path]:
    """Figures of the first `count` scenes of `split`, one per source setting."""
    from occupancy.data import EVAL_SOURCE_SETTINGS, load_dataset, setting_cameras
    from occupancy.evaluate import METRIC_VOXEL_SIZE
    from occupancy.model import load_checkpoint
    from occupancy.precision import resolve_precision

    net, _ = load_checkpoint(model_path)
    predictor = ModelPredictor(net, resolve_precision("auto", torch.device("cpu")))
    paths = []
    for scene in load_dataset(data, split, limit=count):
        grid = scene.grid.sub_grid(voxel_size=METRIC_VOXEL_SIZE)
        for setting in EVAL_SOURCE_SETTINGS:
            path = out / f"{scene.root.name}_{setting}.png"
            paths.append(scene_figure(predictor, scene, setting_cameras(scene, setting), grid, path))
    return paths
