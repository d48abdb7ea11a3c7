"""`occupancy eval`: the paper's depth protocol and simulation-only 3-D metrics for the model and baselines.

Every predictor produces an alpha grid over the workspace; depth maps for the target cameras come from the same
ray-marching code (D rule, fixed sample spacing = the model config's `sample_spacing`), so the rows of the table
differ only in their predictions.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from occupancy import metrics
from occupancy.camera import Camera
from occupancy.data import EVAL_SOURCE_SETTINGS, Scene, head_pose_index, load_dataset, setting_cameras
from occupancy.grid import WorkspaceGrid
from occupancy.model import load_checkpoint
from occupancy.model.network import OccupancyNet, SourceViews, prepare_views
from occupancy.model.renderer import FrozenField, NeuralField
from occupancy.precision import autocast, inference_dtype, resolve_precision
from occupancy.render import AlphaGridMarch, render_rays, sample_rays

METRIC_VOXEL_SIZE = 0.01  # 3-D metrics are computed on the 1 cm ground-truth grid
OCCLUSION_TOL_M = 0.01
PSNR_PIXEL_STRIDE = 2


@dataclass
class Prediction:
    """alpha (nx, ny, nz) float on `grid` for depth marching; occupied (1 cm metric grid) bool."""

    alpha: torch.Tensor
    grid: WorkspaceGrid
    occupied: np.ndarray
    render_rgb: object = None  # callable(camera, uv, background) -> (N, 3) rgb, or None
    exact_alpha: object = None  # callable points_world (M, 3) -> alpha (M,): the field itself, for exact D


@dataclass
class Totals:
    """Pooled sums over pixels/voxels of all evaluated scenes."""

    sums: dict = field(default_factory=dict)

    def add(self, key: str, value: float, count: float = 1.0) -> None:
        s, n = self.sums.get(key, (0.0, 0.0))
        self.sums[key] = (s + value, n + count)

    def mean(self, key: str) -> float:
        s, n = self.sums.get(key, (0.0, 0.0))
        return s / n if n else float("nan")

    def merge(self, other: Totals) -> None:
        for key, (s, n) in other.sums.items():
            self.add(key, s, n)


def field_prediction(
    volume: torch.Tensor,
    field: NeuralField,
    frozen: FrozenField,
    grid: WorkspaceGrid,
    spacing: float,
    precision: str,
    metric_grid: WorkspaceGrid,
    views: SourceViews,
) -> Prediction:
    """What a model predicts from its neural volume (1, C, nx, ny, nz) and source `views` on the workspace `grid`:
    `frozen`'s alpha at the metric grid's voxel centres and at any point (exact D), and colour rendered through
    `field` at the sample `spacing` under `precision` (for PSNR)."""
    alpha = frozen.alpha(volume, torch.from_numpy(metric_grid.centers()).float(), views).view(metric_grid.shape)

    def render_rgb(camera: Camera, uv: np.ndarray, background: torch.Tensor) -> np.ndarray:
        origins, dirs, _ = camera.rays(uv)
        samples = sample_rays(origins, dirs, grid, spacing)
        with torch.inference_mode(), autocast(precision, torch.device("cpu")):
            return render_rays(field, volume, samples, dirs, background, views)["rgb"].float().numpy()

    def exact_alpha(points: torch.Tensor) -> torch.Tensor:
        return frozen.alpha(volume, points, views)

    return Prediction(alpha, metric_grid, alpha.numpy() >= 0.5, render_rgb, exact_alpha)


class ServedPredictor:
    """An exported model folder as the service serves it (`OccupancyEngine`): encoder and U-Net in onnxruntime, in
    fp32 or int8, the renderer MLP through the engine's `FrozenField`."""

    name = "model"

    def __init__(self, engine):
        self.engine = engine

    def predict(self, scene: Scene, sources: list[str], metric_grid: WorkspaceGrid) -> Prediction:
        from occupancy.engine import SourceView

        engine = self.engine
        encoded = engine.encode([SourceView(scene.rgb(n), scene.camera(n)) for n in sources])
        return field_prediction(
            encoded.volume,
            engine.field,
            engine.frozen,
            engine.workspace,
            engine.sample_spacing,
            engine.precision,
            metric_grid,
            encoded.views,
        )


class ModelPredictor:
    """The model as the engine serves it: encoder and U-Net in fp32 (as exported to ONNX), the renderer MLP in
    `precision` (`FrozenField`)."""

    name = "model"

    def __init__(self, net: OccupancyNet, precision: str):
        self.net = net
        self.precision = precision

    @torch.inference_mode()
    def predict(self, scene: Scene, sources: list[str], metric_grid: WorkspaceGrid) -> Prediction:
        cfg = self.net.config
        views = prepare_views(
            [scene.camera(n) for n in sources], [scene.rgb(n) for n in sources], cfg.image_width, cfg.image_height
        )
        volume = self.net.encode_volume(views).float()
        frozen = FrozenField(self.net.field, inference_dtype(self.precision))
        return field_prediction(
            volume, self.net.field, frozen, self.net.grid, cfg.sample_spacing, self.precision, metric_grid, views
        )


class OccupancyGridPredictor:
    """Shared by the baselines: a boolean 1 cm grid used directly as alpha."""

    @staticmethod
    def from_occupied(occupied: np.ndarray, grid: WorkspaceGrid) -> Prediction:
        return Prediction(torch.from_numpy(occupied.astype(np.float32)), grid, occupied)


class EmptyPredictor(OccupancyGridPredictor):
    name = "empty workspace"

    def predict(self, scene, sources, metric_grid):
        return self.from_occupied(np.zeros(metric_grid.shape, bool), metric_grid)


class OraclePredictor(OccupancyGridPredictor):
    name = "GT occupancy (oracle)"

    def predict(self, scene, sources, metric_grid):
        labels, _ = scene.gt_labels()
        return self.from_occupied(labels > 0, metric_grid)


class StereoSGBMPredictor(OccupancyGridPredictor):
    """OpenCV StereoSGBM on the rectified eye pair at the mid head pose, voxelised at 1 cm.

    Points below 1 cm (the table, background by construction for every predictor) are dropped.
    """

    name = "OpenCV StereoSGBM (eye pair, mid)"

    def predict(self, scene, sources, metric_grid):
        mid = head_pose_index(scene, "mid")
        left, right = scene.find("eye_left", mid)[0], scene.find("eye_right", mid)[0]
        pts = stereo_points(scene.camera(left), scene.rgb(left), scene.camera(right), scene.rgb(right))
        pts = pts[metric_grid.contains(pts) & (pts[:, 2] >= metrics.OBJECT_MIN_HEIGHT_M)]
        occupied = np.zeros(metric_grid.shape, bool)
        idx, inside = metric_grid.world_to_index(pts)
        occupied[tuple(idx[inside].T)] = True
        return self.from_occupied(occupied, metric_grid)


def stereo_points(cam_l: Camera, rgb_l: np.ndarray, cam_r: Camera, rgb_r: np.ndarray) -> np.ndarray:
    """World points (N, 3) from SGBM disparity of a rectified stereo pair."""
    size = (cam_l.width, cam_l.height)
    T_r_l = cam_r.T_cam_world @ cam_l.T_world_cam
    dist_l = np.zeros(5) if cam_l.distortion is None else cam_l.distortion
    dist_r = np.zeros(5) if cam_r.distortion is None else cam_r.distortion
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        cam_l.K, dist_l, cam_r.K, dist_r, size, T_r_l[:3, :3], T_r_l[:3, 3].reshape(3, 1).copy(), alpha=0
    )
    maps_l = cv2.initUndistortRectifyMap(cam_l.K, dist_l, R1, P1, size, cv2.CV_32FC1)
    maps_r = cv2.initUndistortRectifyMap(cam_r.K, dist_r, R2, P2, size, cv2.CV_32FC1)
    gray_l = cv2.remap(cv2.cvtColor(rgb_l, cv2.COLOR_RGB2GRAY), *maps_l, cv2.INTER_LINEAR)
    gray_r = cv2.remap(cv2.cvtColor(rgb_r, cv2.COLOR_RGB2GRAY), *maps_r, cv2.INTER_LINEAR)
    block = 5
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=96,
        blockSize=block,
        P1=8 * block * block,
        P2=32 * block * block,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        disp12MaxDiff=1,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    disparity = sgbm.compute(gray_l, gray_r).astype(np.float32) / 16.0
    points_rect = cv2.reprojectImageTo3D(disparity, Q)
    valid = (disparity > 0) & np.isfinite(points_rect).all(-1)
    p_rect = points_rect[valid].astype(np.float64)
    p_cam = p_rect @ R1  # rectified -> original left camera frame (R1 maps original -> rectified)
    T = cam_l.T_world_cam
    return p_cam @ T[:3, :3].T + T[:3, 3]


def target_cameras(scene: Scene) -> list[str]:
    """The paper's 4 target viewpoints: the static cameras and the head RGB-D camera at the middle head pose."""
    return scene.find("static_rgbd") + scene.find("head_rgbd", head_pose_index(scene, "mid"))


def marched_depth(march: AlphaGridMarch, pred: Prediction, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) z-depth (m) of `camera`'s pixels by the D rule (NaN: no hit), and (H, W) z-depth where each pixel's
    ray leaves the workspace (the no-hit rule's depth)."""
    origins, dirs, z_scale = camera.rays()
    t_hit, _, t_exit = march.march(origins, dirs, pred.exact_alpha)
    shape = (camera.height, camera.width)
    return (t_hit.numpy() * z_scale).reshape(shape), (t_exit.numpy() * z_scale).reshape(shape)


def evaluate_prediction(
    scene: Scene, sources: list[str], pred: Prediction, metric_grid: WorkspaceGrid, spacing: float, totals: Totals
) -> dict:
    """Add this scene's figures to `totals`; returns per-scene depth maps for figures."""
    src = [(scene.camera(n), scene.depth(n)) for n in sources]
    labels, _ = scene.gt_labels()
    gt = labels > 0
    totals.add("iou", metrics.iou(pred.occupied, gt))
    cd = metrics.chamfer_distance(pred.occupied, gt, metric_grid)
    if np.isfinite(cd):
        totals.add("chamfer_m", cd)
    totals.add("completeness", metrics.completeness(pred.occupied, gt))
    surf = metrics.surface_voxels(gt)
    surf_pts = metric_grid.index_to_world(np.argwhere(surf))
    hidden = ~metrics.visible_from_sources(surf_pts, src, OCCLUSION_TOL_M)
    hidden_idx = np.argwhere(surf)[hidden]
    totals.add("occluded_voxel_recall", float(pred.occupied[tuple(hidden_idx.T)].sum()), float(len(hidden_idx)))
    depth_maps = {}
    march = AlphaGridMarch(pred.alpha, pred.grid, spacing)
    for name in target_cameras(scene):
        cam = scene.camera(name)
        sensor = scene.depth(name)
        masks = metrics.sensor_masks(cam, sensor, metric_grid)
        pred_depth, exit_depth = marched_depth(march, pred, cam)
        depth_maps[name] = pred_depth
        obj = masks["object"]
        filled = metrics.depth_with_no_hit_rule(pred_depth, exit_depth)
        err = np.abs(filled - sensor)
        totals.add("mae_depth_m", float(err[obj].sum()), float(obj.sum()))
        occluded = obj.copy()
        obj_pts = masks["points"][obj]
        occluded[obj] = ~metrics.visible_from_sources(obj_pts, src, OCCLUSION_TOL_M)
        totals.add("mae_occluded_m", float(err[occluded].sum()), float(occluded.sum()))
        totals.add("coverage", float(np.isfinite(pred_depth[obj]).sum()), float(obj.sum()))
        table = masks["table"]
        fp = metrics.free_space_false_positive_rate(cam, pred_depth, table)
        if np.isfinite(fp):
            totals.add("free_space_fp", fp * table.sum(), float(table.sum()))
        if pred.render_rgb is not None:
            uv = cam.pixel_grid().reshape(cam.height, cam.width, 2)[::PSNR_PIXEL_STRIDE, ::PSNR_PIXEL_STRIDE]
            uv = uv.reshape(-1, 2)
            ui, vi = uv[:, 0].astype(int), uv[:, 1].astype(int)
            bg = torch.from_numpy(scene.empty(name)[vi, ui]).float() / 255.0
            rgb = pred.render_rgb(cam, uv, bg)
            totals.add("psnr", metrics.psnr(rgb, scene.rgb(name)[vi, ui] / 255.0))
    return depth_maps


def summarize(totals: Totals) -> dict:
    keys = [
        "mae_depth_m",
        "mae_occluded_m",
        "free_space_fp",
        "coverage",
        "psnr",
        "iou",
        "chamfer_m",
        "completeness",
        "occluded_voxel_recall",
    ]
    return {k: totals.mean(k) for k in keys}


def scene_totals(
    net: OccupancyNet,
    scenes: list[Scene],
    precision: str,
    setting: str = "left_lmr",
    sources_of: Callable[[Scene], list[str]] | None = None,
) -> list[Totals]:
    """Per scene, the sums behind `validate` for `net` under one source setting, without PSNR (no RGB render).

    sources_of: a scene's source camera names, in place of the named `setting`'s."""
    metric_grid = scenes[0].grid.sub_grid(voxel_size=METRIC_VOXEL_SIZE)
    predictor = ModelPredictor(net, precision)
    per_scene = []
    for scene in scenes:
        sources = sources_of(scene) if sources_of is not None else setting_cameras(scene, setting)
        pred = predictor.predict(scene, sources, metric_grid)
        pred.render_rgb = None
        totals = Totals()
        evaluate_prediction(scene, sources, pred, metric_grid, net.config.sample_spacing, totals)
        per_scene.append(totals)
    return per_scene


def pooled(per_scene: list[Totals]) -> Totals:
    """The sums of all scenes together (pooled over their pixels and voxels)."""
    totals = Totals()
    for scene in per_scene:
        totals.merge(scene)
    return totals


def scene_depth_mae(per_scene: list[Totals]) -> np.ndarray:
    """(scenes,) depth MAE (m) of each scene's object pixels, from `scene_totals`."""
    return np.array([totals.mean("mae_depth_m") for totals in per_scene])


def validate(net: OccupancyNet, scenes: list[Scene], precision: str, setting: str = "left_lmr") -> dict:
    """The figures of `summarize` for `net` on `scenes` under one source setting, without PSNR (no RGB render):
    the checkpoint selection of training."""
    return summarize(pooled(scene_totals(net, scenes, precision, setting)))


def run_eval(
    model_path: str | None,
    data: str,
    split: str = "eval",
    limit: int | None = None,
    baselines: bool = True,
    settings: list[str] | None = None,
    progress: bool = True,
    served: str | None = None,
    onnx_precision: str = "auto",
) -> dict:
    """Evaluate the model (if given) and the baselines under every source setting; returns the result rows.

    model_path: a checkpoint, run in torch (encoder and U-Net fp32, MLP as served); or `served`, an exported model
    folder run through the engine with its ONNX files in `onnx_precision`.

    A setting fixes the source views: the model's input, and for every predictor the views that define
    "occluded" (hidden from all of them). SGBM always reads the mid-pose eye pair; empty and oracle read nothing.
    """
    scenes = load_dataset(data, split, limit=limit)
    settings = settings or list(EVAL_SOURCE_SETTINGS)
    rows = []
    spacing = 0.005
    predictors: list[tuple[object, dict]] = []
    if model_path is not None:
        net, ckpt = load_checkpoint(model_path)
        spacing = net.config.sample_spacing
        info = {"n_train": ckpt.get("train_scene_count"), "steps": ckpt.get("step"), "model_path": str(model_path)}
        predictors.append((ModelPredictor(net, resolve_precision("auto", torch.device("cpu"))), info))
    if served is not None:
        from occupancy.engine import OccupancyEngine

        engine = OccupancyEngine(served, onnx_precision=onnx_precision)
        spacing = engine.sample_spacing
        info = {
            "n_train": engine.manifest["training"].get("train_scenes"),
            "steps": engine.manifest["training"].get("steps"),
            "model_path": str(served),
            "onnx_precision": engine.onnx_precision,
        }
        predictors.append((ServedPredictor(engine), info))
    if baselines:
        predictors += [(StereoSGBMPredictor(), {}), (EmptyPredictor(), {}), (OraclePredictor(), {})]
    metric_grid = scenes[0].grid.sub_grid(voxel_size=METRIC_VOXEL_SIZE)
    for setting in settings:
        for predictor, info in predictors:
            totals = Totals()
            for scene in tqdm(scenes, desc=f"{predictor.name} / {setting}", disable=not progress):
                sources = setting_cameras(scene, setting)
                pred = predictor.predict(scene, sources, metric_grid)
                evaluate_prediction(scene, sources, pred, metric_grid, spacing, totals)
            rows.append(
                {
                    "predictor": predictor.name,
                    "setting": setting,
                    "scenes": len(scenes),
                    "sample_spacing_m": spacing,
                    **info,
                    **summarize(totals),
                }
            )
    return {"rows": rows, "sample_spacing_m": spacing, "metric_voxel_size_m": METRIC_VOXEL_SIZE, "split": split}


SETTING_LABELS = {
    "left_mid": "Left eye, mid pose",
    "stereo_mid": "Left + right eye, mid pose",
    "left_lmr": "Left eye, Left+Mid+Right poses",
}


def merge_results(results: dict, others: list[dict]) -> dict:
    """Rows of earlier runs (e.g. the N_train ablation) appended after `results`' rows."""
    merged = dict(results)
    merged["rows"] = list(results["rows"]) + [r for o in others for r in o["rows"]]
    return merged


def results_markdown(results: dict) -> str:
    """The analogue of the paper's Table 1 as markdown."""
    head = (
        "| predictor | source views (setting) | N_train | steps | MAE_depth (mm) | MAE occluded (mm) | "
        "free-space FP | PSNR (dB) | IoU | Chamfer (mm) | completeness | occluded-voxel recall |"
    )
    lines = [head, "|" + "---|" * 12]

    def num(v, scale=1.0, fmt=".1f", unit=""):
        return "-" if v is None or not np.isfinite(v) else f"{scale * v:{fmt}}{unit}"

    for r in results["rows"]:
        lines.append(
            f"| {r['predictor']} | {SETTING_LABELS[r['setting']]} | {r.get('n_train') or '-'} | "
            f"{r.get('steps') or '-'} | {num(r['mae_depth_m'], 1000)} | {num(r['mae_occluded_m'], 1000)} | "
            f"{num(r['free_space_fp'], 100, unit=' %')} | {num(r['psnr'], fmt='.2f')} | {num(r['iou'], fmt='.3f')} | "
            f"{num(r['chamfer_m'], 1000)} | {num(r['completeness'], 100, unit=' %')} | "
            f"{num(r['occluded_voxel_recall'], 100, unit=' %')} |"
        )
    lines += [
        "",
        f"Depth: D rule (cumulative alpha >= 0.5) at a fixed {1000 * results['sample_spacing_m']:.0f} mm "
        f"sample spacing, no-hit pixels scored at the workspace exit depth; 3-D metrics on the "
        f"{100 * results['metric_voxel_size_m']:.0f} cm GT grid. Occlusion is with respect to the setting's "
        "source views (SGBM always reads the mid-pose eye pair).",
    ]
    return "\n".join(lines) + "\n"


def json_safe(value):
    """The same structure with non-finite floats as None: strict JSON (no NaN), as HTTP clients expect."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, float | np.floating):
        return float(value) if np.isfinite(value) else None
    return value


def write_results(results: dict, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(json_safe(results), indent=2, allow_nan=False))
    (out / "results.md").write_text(results_markdown(results))
