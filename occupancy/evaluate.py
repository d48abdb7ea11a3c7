"""`occupancy eval`: the paper's depth protocol and simulation-only 3-D metrics for the model and baselines.

Every predictor produces an alpha grid over the workspace; depth maps for the target cameras come from the same
ray-marching code (D rule, fixed sample spacing = the model config's `sample_spacing`), so the rows of the table
differ only in their predictions.

Several datasets (e.g. the default rig's eval scenes and scenes of held-out rigs) are evaluated one after the other,
one block of rows each; every setting's source views are built per scene from its own cameras (data.setting_cameras),
so a block may mix rigs. `acceptance_lines` reads the issue's acceptance questions off the results.
"""

from __future__ import annotations

import dataclasses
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
from occupancy.data import (
    EVAL_SOURCE_SETTINGS,
    EVAL_VIEW_SETTINGS,
    POSE_ERROR_DEG,
    POSE_ERROR_M,
    DataError,
    Scene,
    SettingUnavailable,
    dataset_origin,
    expand_settings,
    head_pose_index,
    load_dataset,
    setting_cameras,
    setting_source_cameras,
    setting_view_count,
)
from occupancy.grid import WorkspaceGrid
from occupancy.model import load_checkpoint
from occupancy.model.network import OccupancyNet, SourceViews, prepare_views
from occupancy.model.renderer import FrozenField, NeuralField
from occupancy.model_files import SGBM_PREDICTOR
from occupancy.pose_refinement import PosePrior, refine_views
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

    def __init__(self, engine, pose_prior: PosePrior | None = None):
        self.engine = engine
        self.pose_prior = pose_prior

    def predict(
        self, scene: Scene, sources: list[str], metric_grid: WorkspaceGrid, cameras: list[Camera] | None = None
    ) -> Prediction:
        """cameras: the poses the sources are given with (default: the scene's), e.g. perturbed ones."""
        from occupancy.engine import SourceView

        engine = self.engine
        cameras = [scene.camera(n) for n in sources] if cameras is None else cameras
        views = [SourceView(scene.rgb(n), c) for n, c in zip(sources, cameras, strict=True)]
        encoded = engine.encode(views, pose_prior=self.pose_prior)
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

    def __init__(self, net: OccupancyNet, precision: str, pose_prior: PosePrior | None = None):
        self.net = net
        self.precision = precision
        self.pose_prior = pose_prior

    @torch.inference_mode()
    def predict(
        self, scene: Scene, sources: list[str], metric_grid: WorkspaceGrid, cameras: list[Camera] | None = None
    ) -> Prediction:
        """cameras: the poses the sources are given with (default: the scene's), e.g. perturbed ones."""
        cfg = self.net.config
        cameras = [scene.camera(n) for n in sources] if cameras is None else cameras
        images = [scene.rgb(n) for n in sources]
        views = prepare_views(cameras, images, cfg.image_width, cfg.image_height, self.net.grid)
        if self.pose_prior is not None:
            views, _ = refine_views(views, self.pose_prior)
        volume = self.net.encode_volume(views).float()
        frozen = FrozenField(self.net.field, inference_dtype(self.precision))
        return field_prediction(
            volume, self.net.field, frozen, self.net.grid, cfg.sample_spacing, self.precision, metric_grid, views
        )


class OccupancyGridPredictor:
    """Shared by the baselines: a boolean 1 cm grid used directly as alpha. They read no source views (`cameras` is
    ignored), so one prediction per scene serves every setting."""

    uses_sources = False

    @staticmethod
    def from_occupied(occupied: np.ndarray, grid: WorkspaceGrid) -> Prediction:
        return Prediction(torch.from_numpy(occupied.astype(np.float32)), grid, occupied)


class EmptyPredictor(OccupancyGridPredictor):
    name = "empty workspace"

    def predict(self, scene, sources, metric_grid, cameras=None):
        return self.from_occupied(np.zeros(metric_grid.shape, bool), metric_grid)


class OraclePredictor(OccupancyGridPredictor):
    name = "GT occupancy (oracle)"
    needs_ground_truth = True  # scenes without it (recorded ones) are left out of its rows

    def predict(self, scene, sources, metric_grid, cameras=None):
        labels, _ = scene.gt_labels()
        return self.from_occupied(labels > 0, metric_grid)


class StereoSGBMPredictor(OccupancyGridPredictor):
    """OpenCV StereoSGBM on the rectified eye pair at the mid head pose, voxelised at 1 cm.

    Points below 1 cm (the table, background by construction for every predictor) are dropped.
    """

    name = SGBM_PREDICTOR

    def predict(self, scene, sources, metric_grid, cameras=None):
        mid = head_pose_index(scene, "mid")
        pair = [scene.find(role, mid) for role in ("eye_left", "eye_right")]
        if not all(pair):
            raise SettingUnavailable(
                scene.root / "cameras.json",
                f"has no eye_left and eye_right pair at head pose {mid}, which the SGBM baseline reads; "
                "--no-baselines leaves the baselines out",
            )
        left, right = pair[0][0], pair[1][0]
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


def target_cameras(scene: Scene, sources: list[str] | None = None) -> list[str]:
    """The paper's 4 target viewpoints: the static cameras and the head RGB-D camera at the middle head pose, less
    any of them that is a source view (static_only: the static cameras are the sources, the head camera the target)."""
    targets = scene.find("static_rgbd") + scene.find("head_rgbd", head_pose_index(scene, "mid"))
    return [t for t in targets if t not in set(sources or ())]


def marched_depth(march: AlphaGridMarch, pred: Prediction, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) z-depth (m) of `camera`'s pixels by the D rule (NaN: no hit), and (H, W) z-depth where each pixel's
    ray leaves the workspace (the no-hit rule's depth)."""
    origins, dirs, z_scale = camera.rays()
    t_hit, _, t_exit = march.march(origins, dirs, pred.exact_alpha)
    shape = (camera.height, camera.width)
    return (t_hit.numpy() * z_scale).reshape(shape), (t_exit.numpy() * z_scale).reshape(shape)


def evaluate_prediction(
    scene: Scene,
    sources: list[str],
    pred: Prediction,
    metric_grid: WorkspaceGrid,
    spacing: float,
    totals: Totals,
    psnr: bool = True,
) -> dict:
    """Add this scene's figures to `totals`; returns per-scene depth maps for figures. A scene without 3-D ground
    truth (a recorded one) adds its depth-map figures only. psnr=False skips the colour renders behind PSNR (about
    nine tenths of a served scene's time)."""
    # the true poses and depths: what is occluded in fact; unknown in a recorded scene whose source views are RGB
    # only (no occluded-surface figures there)
    known = scene.has_ground_truth or all(scene.has_depth(n) for n in sources)
    src = [(scene.camera(n), scene.depth(n)) for n in sources] if known else None
    if scene.has_ground_truth:
        add_grid_figures(scene, src, pred, metric_grid, totals)
    depth_maps = {}
    march = AlphaGridMarch(pred.alpha, pred.grid, spacing)
    for name in target_cameras(scene, sources):
        head = scene.cameras[name].role == "head_rgbd"
        cam = scene.camera(name)
        sensor = scene.depth(name)
        masks = metrics.sensor_masks(cam, sensor, metric_grid)
        pred_depth, exit_depth = marched_depth(march, pred, cam)
        depth_maps[name] = pred_depth
        obj = masks["object"]
        filled = metrics.depth_with_no_hit_rule(pred_depth, exit_depth)
        err = np.abs(filled - sensor)
        totals.add("mae_depth_m", float(err[obj].sum()), float(obj.sum()))
        if head:  # the head RGB-D target alone: static_only is scored there only, so it compares with this
            totals.add("mae_depth_head_m", float(err[obj].sum()), float(obj.sum()))
        if src is not None:
            occluded = obj.copy()
            occluded[obj] = ~metrics.visible_from_sources(masks["points"][obj], src, OCCLUSION_TOL_M)
            totals.add("mae_occluded_m", float(err[occluded].sum()), float(occluded.sum()))
            if head:
                totals.add("mae_occluded_head_m", float(err[occluded].sum()), float(occluded.sum()))
        totals.add("coverage", float(np.isfinite(pred_depth[obj]).sum()), float(obj.sum()))
        table = masks["table"]
        fp = metrics.free_space_false_positive_rate(cam, pred_depth, table)
        if np.isfinite(fp):
            totals.add("free_space_fp", fp * table.sum(), float(table.sum()))
        if psnr and pred.render_rgb is not None:
            uv = cam.pixel_grid().reshape(cam.height, cam.width, 2)[::PSNR_PIXEL_STRIDE, ::PSNR_PIXEL_STRIDE]
            uv = uv.reshape(-1, 2)
            ui, vi = uv[:, 0].astype(int), uv[:, 1].astype(int)
            bg = torch.from_numpy(scene.empty(name)[vi, ui]).float() / 255.0
            rgb = pred.render_rgb(cam, uv, bg)
            totals.add("psnr", metrics.psnr(rgb, scene.rgb(name)[vi, ui] / 255.0))
    return depth_maps


def add_grid_figures(
    scene: Scene, src: list[tuple[Camera, np.ndarray]], pred: Prediction, metric_grid: WorkspaceGrid, totals: Totals
) -> None:
    """The 3-D figures of a scene with ground truth: IoU, free-voxel FP, Chamfer, completeness and the recall of the
    surface voxels no source (camera, sensor depth) sees."""
    labels, _ = scene.gt_labels()
    gt = labels > 0
    totals.add("iou", metrics.iou(pred.occupied, gt))
    free = float((~gt).sum())
    if free:  # pooled over the free voxels of all scenes
        totals.add("free_voxel_fp", metrics.free_voxel_false_positive_rate(pred.occupied, gt) * free, free)
    cd = metrics.chamfer_distance(pred.occupied, gt, metric_grid)
    if np.isfinite(cd):
        totals.add("chamfer_m", cd)
    totals.add("completeness", metrics.completeness(pred.occupied, gt))
    surf = metrics.surface_voxels(gt)
    surf_pts = metric_grid.index_to_world(np.argwhere(surf))
    hidden = ~metrics.visible_from_sources(surf_pts, src, OCCLUSION_TOL_M)
    hidden_idx = np.argwhere(surf)[hidden]
    totals.add("occluded_voxel_recall", float(pred.occupied[tuple(hidden_idx.T)].sum()), float(len(hidden_idx)))


def summarize(totals: Totals) -> dict:
    """Pooled means: depth MAEs over object pixels of the target cameras (all targets; `_head_`: the head RGB-D
    target only), free_space_fp over their bare-table pixels, free_voxel_fp over the GT-free voxels of all scenes
    (`metrics.free_voxel_false_positive_rate`); IoU, Chamfer and completeness means over scenes, PSNR over target
    views."""
    keys = [
        "mae_depth_m",
        "mae_occluded_m",
        "mae_depth_head_m",
        "mae_occluded_head_m",
        "free_voxel_fp",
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
        if sources_of is not None:
            sources, cameras = sources_of(scene), None
        else:
            sources, cameras = setting_cameras(scene, setting), setting_source_cameras(scene, setting)
        pred = predictor.predict(scene, sources, metric_grid, cameras)
        totals = Totals()
        evaluate_prediction(scene, sources, pred, metric_grid, net.config.sample_spacing, totals, psnr=False)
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


def build_predictors(
    model_path: str | None,
    served: str | None,
    onnx_precision: str,
    baselines: bool,
    pose_prior: PosePrior | None = None,
) -> tuple[list[tuple[object, dict]], float]:
    """(predictor, row info) pairs of `run_eval` and the sample spacing (the model's; 5 mm for the baselines alone).
    With `pose_prior` the model refines its source poses from the images (`pose_refinement`)."""
    spacing = 0.005
    predictors: list[tuple[object, dict]] = []
    refinement = {} if pose_prior is None else {"pose_refinement": dataclasses.asdict(pose_prior)}
    if model_path is not None:
        net, ckpt = load_checkpoint(model_path)
        spacing = net.config.sample_spacing
        info = {
            "n_train": ckpt.get("train_scene_count"),
            "steps": ckpt.get("step"),
            "model_path": str(model_path),
            **refinement,
        }
        precision = resolve_precision("auto", torch.device("cpu"))
        predictors.append((ModelPredictor(net, precision, pose_prior), info))
    if served is not None:
        from occupancy.engine import OccupancyEngine

        engine = OccupancyEngine(served, onnx_precision=onnx_precision)
        spacing = engine.sample_spacing
        info = {
            "n_train": engine.manifest["training"].get("train_scenes"),
            "steps": engine.manifest["training"].get("steps"),
            "model_path": str(served),
            "onnx_precision": engine.onnx_precision,
            **refinement,
        }
        predictors.append((ServedPredictor(engine, pose_prior), info))
    if baselines:
        predictors += [(StereoSGBMPredictor(), {}), (EmptyPredictor(), {}), (OraclePredictor(), {})]
    return predictors, spacing


def setting_definition(setting: str) -> str:
    return EVAL_VIEW_SETTINGS.get(setting) or SETTING_LABELS.get(setting, setting)


def evaluate_dataset(
    scenes: list[Scene],
    predictors: list[tuple[object, dict]],
    settings: list[str],
    spacing: float,
    progress: bool = False,
    label: str = "",
    psnr: bool = True,
) -> tuple[list[dict], dict]:
    """Every predictor under every setting on `scenes`: (rows, per-setting info: definition, source view counts, the
    scenes with fewer head poses than a left_nN setting asks for).

    Each scene's sources come from its own cameras (`setting_cameras`; `setting_source_cameras` the poses the
    predictor is given); the baselines, which read no sources, predict once per scene for all settings. Scenes
    without 3-D ground truth (recorded ones) give depth-map figures only, and the oracle leaves them out; each row
    counts the scenes it scored. psnr=False leaves the colour renders behind PSNR out."""
    totals = {(setting, k): Totals() for setting in settings for k in range(len(predictors))}
    scored = dict.fromkeys(totals, 0)
    views: dict[str, list[int]] = {setting: [] for setting in settings}
    short: dict[str, list[str]] = {setting: [] for setting in settings}
    for scene in tqdm(scenes, desc=label or "eval", disable=not progress):
        metric_grid = scene.grid.sub_grid(voxel_size=METRIC_VOXEL_SIZE)
        fixed: dict[int, Prediction] = {}
        for setting in settings:
            try:
                sources = setting_cameras(scene, setting)
            except SettingUnavailable as e:
                raise SettingUnavailable(e.path, f"{e.problem}; --settings picks the settings your rig has") from None
            cameras = setting_source_cameras(scene, setting)
            views[setting].append(len(sources))
            wanted = setting_view_count(setting)
            if wanted is not None and scene.num_head_poses < wanted:
                short[setting].append(scene.root.name)
            for k, (predictor, _) in enumerate(predictors):
                if getattr(predictor, "needs_ground_truth", False) and not scene.has_ground_truth:
                    continue
                if getattr(predictor, "uses_sources", True):
                    pred = predictor.predict(scene, sources, metric_grid, cameras)
                else:
                    if k not in fixed:
                        fixed[k] = predictor.predict(scene, sources, metric_grid)
                    pred = fixed[k]
                evaluate_prediction(scene, sources, pred, metric_grid, spacing, totals[(setting, k)], psnr=psnr)
                scored[(setting, k)] += 1
    rows = [
        {
            "predictor": predictor.name,
            "setting": setting,
            "scenes": scored[(setting, k)],
            "sample_spacing_m": spacing,
            **info,
            **summarize(totals[(setting, k)]),
        }
        for setting in settings
        for k, (predictor, info) in enumerate(predictors)
    ]
    info = {
        setting: {
            "definition": setting_definition(setting),
            "views": {"min": min(views[setting], default=0), "max": max(views[setting], default=0)},
            "requested_views": setting_view_count(setting),
            "scenes_with_fewer_poses": short[setting],
        }
        for setting in settings
    }
    return rows, info


def run_eval(
    model_path: str | None,
    data: str | Path | list,
    split: str = "eval",
    limit: int | None = None,
    baselines: bool = True,
    settings: list[str] | None = None,
    progress: bool = True,
    served: str | None = None,
    onnx_precision: str = "auto",
    pose_prior: PosePrior | None = None,
    psnr: bool = True,
) -> dict:
    """Evaluate the model (if given) and the baselines under every source setting; returns the result rows.

    data: a dataset folder, or several (e.g. the default rig's eval scenes, then held-out rigs'): each is evaluated
    on its own, one block; every row names its dataset ("data"), and "datasets" lists the blocks in order, each with
    its rig family file and seed (`data.dataset_origin`) and settings (definition, source view counts, rows). The
    first dataset is the in-distribution reference of `acceptance_lines`.

    settings: names of `data.EVAL_SETTINGS` and presets (`data.EVAL_SETTING_PRESETS`: "views"); default the paper's
    three (left_mid, stereo_mid, left_lmr).

    model_path: a checkpoint, run in torch (encoder and U-Net fp32, MLP as served); or `served`, an exported model
    folder run through the engine with its ONNX files in `onnx_precision`. With `pose_prior` the model refines its
    source poses from the images in every setting (`occupancy.pose_refinement`; the baselines read no poses).
    psnr=False leaves the colour renders out (PSNR null): a served eval then takes about a tenth of the time.

    A setting fixes the source views: the model's input, and for every predictor the views that define
    "occluded" (hidden from all of them) and the targets (the RGB-D targets less the sources). SGBM always reads the
    mid-pose eye pair; empty and oracle read nothing.
    """
    datasets = [str(data)] if isinstance(data, str | Path) else [str(d) for d in data]
    if not datasets:
        raise ValueError("run_eval: no dataset")
    for root in datasets:
        if datasets.count(root) > 1:
            raise DataError(root, "named twice in the datasets to evaluate")
    settings = expand_settings(list(settings or EVAL_SOURCE_SETTINGS))
    predictors, spacing = build_predictors(model_path, served, onnx_precision, baselines, pose_prior)
    rows, blocks = [], []
    for root in datasets:
        scenes = load_dataset(root, split, limit=limit)
        block_rows, info = evaluate_dataset(scenes, predictors, settings, spacing, progress, root, psnr=psnr)
        rows += [{**r, "data": root} for r in block_rows]
        family, seed = dataset_origin(root)
        blocks.append(
            {
                "data": root,
                "split": split,
                "scenes": len(scenes),
                "scene_names": [scene.root.name for scene in scenes],
                "rig_family_file": family,
                "seed": seed,
                "settings": info,
            }
        )
    results = {
        "rows": rows,
        "datasets": blocks,
        "sample_spacing_m": spacing,
        "metric_voxel_size_m": METRIC_VOXEL_SIZE,
        "split": split,
        "psnr": psnr,  # False: rendered without colour (--no-psnr), PSNR null
    }
    return structured(results)


SETTING_LABELS = {
    "left_mid": "Left eye, mid pose",
    "stereo_mid": "Left + right eye, mid pose",
    "left_lmr": "Left eye, Left+Mid+Right poses",
    "left_n1": "Left eye, 1 pose (mid)",
    "left_n2": "Left eye, 2 poses (ends)",
    "left_n3": "Left eye, 3 evenly spaced poses",
    "left_n5": "Left eye, 5 evenly spaced poses",
    "left_n8": "Left eye, 8 evenly spaced poses",
    "static_only": "Static cameras (colour) only; head target",
    "left_lmr_pose_error": (f"Left eye, L+M+R, poses off {1000 * POSE_ERROR_M:g} mm / {POSE_ERROR_DEG:g} deg"),
}


def dataset_blocks(results: dict) -> list[tuple[dict | None, list[dict]]]:
    """(dataset entry or None, its rows) per block, in order: the "datasets" entries, then rows of any other dataset
    (included results); rows without "data" (results of before several datasets) belong to the first block."""
    metas = list(results.get("datasets") or [])
    default = metas[0]["data"] if metas else None
    groups: dict = {}
    for r in results["rows"]:
        groups.setdefault(r.get("data", default), []).append(r)
    blocks = [(meta, groups.pop(meta["data"], [])) for meta in metas]
    blocks += [({"data": key} if key is not None else None, rs) for key, rs in groups.items()]
    return blocks


def structured(results: dict) -> dict:
    """`results` with each "datasets" entry's settings holding their rows (per dataset, per setting), rebuilt from
    the flat "rows" (the list every caller reads) so the two never disagree."""
    if not results.get("datasets"):
        return results
    out = dict(results)
    out["datasets"] = []
    for meta, rows in dataset_blocks(results):
        meta = dict(meta or {})
        settings = {name: dict(entry) for name, entry in (meta.get("settings") or {}).items()}
        for entry in settings.values():
            entry["rows"] = []
        for r in rows:
            settings.setdefault(r["setting"], {"definition": setting_definition(r["setting"]), "rows": []})
            settings[r["setting"]]["rows"].append(r)
        meta["settings"] = settings
        out["datasets"].append(meta)
    return out


def merge_results(results: dict, others: list[dict]) -> dict:
    """Rows of earlier runs (e.g. the N_train ablation) appended after `results`' rows: in the block of their
    dataset, rows of results that name none in the first block."""
    merged = dict(results)
    merged["rows"] = list(results["rows"]) + [r for o in others for r in o["rows"]]
    metas = list(results.get("datasets") or [])
    known = {m["data"] for m in metas}
    for o in others:
        for m in o.get("datasets") or []:
            if m["data"] not in known:
                metas.append(m)
                known.add(m["data"])
    if metas:
        merged["datasets"] = metas
    return structured(merged)


def _num(v, scale=1.0, fmt=".1f", unit=""):
    return "-" if v is None or not np.isfinite(v) else f"{scale * v:{fmt}}{unit}"


def _table(rows: list[dict]) -> list[str]:
    head = (
        "| predictor | source views (setting) | N_train | steps | MAE_depth (mm) | MAE occluded (mm) | "
        "free-space FP (voxels) | IoU | free-space FP (table px) | PSNR (dB) | Chamfer (mm) | completeness | "
        "occluded-voxel recall |"
    )
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        lines.append(
            f"| {r['predictor']} | {SETTING_LABELS.get(r['setting'], r['setting'])} | {r.get('n_train') or '-'} | "
            f"{r.get('steps') or '-'} | {_num(r['mae_depth_m'], 1000)} | {_num(r['mae_occluded_m'], 1000)} | "
            f"{_num(r.get('free_voxel_fp'), 100, '.2f', ' %')} | {_num(r['iou'], fmt='.3f')} | "
            f"{_num(r['free_space_fp'], 100, unit=' %')} | {_num(r['psnr'], fmt='.2f')} | "
            f"{_num(r['chamfer_m'], 1000)} | {_num(r['completeness'], 100, unit=' %')} | "
            f"{_num(r['occluded_voxel_recall'], 100, unit=' %')} |"
        )
    return lines


def _setting_notes(meta: dict | None) -> list[str]:
    """One line per per-scene setting of the block: its definition and source view count, and where scenes had
    fewer head poses than it asks for."""
    notes = []
    for name, entry in ((meta or {}).get("settings") or {}).items():
        if name not in EVAL_VIEW_SETTINGS or "views" not in entry:
            continue
        lo, hi = entry["views"]["min"], entry["views"]["max"]
        note = f"- `{name}`: {entry['definition']}; source views: {lo if lo == hi else f'{lo}-{hi}'}"
        short = entry.get("scenes_with_fewer_poses") or []
        if short:
            note += (
                f". **{len(short)} of {meta.get('scenes', '?')} scenes have fewer than {entry['requested_views']} "
                f"head poses: all their poses used** ({', '.join(short)})"
            )
        notes.append(note + ".")
    return notes


def results_markdown(results: dict) -> str:
    """The analogue of the paper's Table 1 as markdown: one table per dataset, then the acceptance lines."""
    blocks = dataset_blocks(results)
    lines: list[str] = []
    for index, (meta, rows) in enumerate(blocks):
        if meta is not None:
            where = []
            if "scenes" in meta:
                where.append(f"{meta['split']} split, {meta['scenes']} scene{'' if meta['scenes'] == 1 else 's'}")
            if len(blocks) > 1:
                where.append("in-distribution reference" if index == 0 else "held out")
            lines += [f"### {meta['data']}" + (f" ({'; '.join(where)})" if where else ""), ""]
        lines += _table(rows)
        notes = _setting_notes(meta)
        if notes:
            lines += ["", *notes]
        lines.append("")
    lines += [
        f"Depth: D rule (cumulative alpha >= 0.5) at a fixed {1000 * results['sample_spacing_m']:.0f} mm "
        f"sample spacing, no-hit pixels scored at the workspace exit depth; 3-D metrics on the "
        f"{100 * results['metric_voxel_size_m']:.0f} cm GT grid. Occlusion is with respect to the setting's "
        "source views (SGBM always reads the mid-pose eye pair; a recorded scene whose source views have no depth "
        "image adds no occluded-surface figure). Targets: the static RGB-D cameras and the head RGB-D "
        "camera at the mid pose, less any source (static_only: the head camera only). Free-space FP (voxels): share "
        "of the GT-free voxels of the grid, seen or not, predicted occupied; (table px): share of the targets' "
        "bare-table pixels where the prediction hits >= 1 cm above the table.",
    ]
    priors = {json.dumps(r["pose_refinement"], sort_keys=True) for r in results["rows"] if r.get("pose_refinement")}
    for prior in map(json.loads, sorted(priors)):
        plane = prior.get("table_plane_world")
        table = ""
        if plane is not None:
            table = f", with the table plane {plane[0]:g} x + {plane[1]:g} y + {plane[2]:g} z = {plane[3]:g}"
        lines += [
            "",
            f"The model refined its source poses from the images in every setting (`occupancy.pose_refinement`, "
            f"prior {1000 * prior['position_m']:g} mm / {prior['rotation_deg']:g} deg{table}).",
        ]
    acceptance = acceptance_lines(results)
    if acceptance:
        lines += ["", "Acceptance:", "", *(f"    {a}" for a in acceptance)]
    return "\n".join(lines) + "\n"


MODEL_NAME = ModelPredictor.name
SGBM_NAME = StereoSGBMPredictor.name
THREE_VIEW_SETTINGS = ("left_lmr", "left_n3")  # the same poses (data.evenly_spaced_poses); the first present counts
ACCEPTANCE = {
    "occluded_vs_sgbm": 0.7,  # model occluded-surface MAE <= 0.7 x SGBM's (3 views, same targets and occlusion)
    "pose_error_ratio": 1.15,  # MAE with 2 mm / 0.3 deg pose error <= 1.15 x MAE with exact poses
    "static_vs_lmr": 1.25,  # static_only MAE <= 1.25 x left_lmr's at the same (head) targets
    "monotone_tol_m": 0.0003,  # each of left_n1 -> n2 -> n3 -> n5 -> n8 at most 0.3 mm above the one before
    "held_out_ratio_max": 1.25,  # held-out / in-distribution 3-view MAE of the same model
}


def _same_scenes(a: dict, b: dict) -> bool:
    """Whether two dataset blocks of `run_eval` hold the same simulated scenes through different rigs: the same
    seed and scene names, another rig family file."""
    return (
        a.get("seed") is not None
        and a.get("seed") == b.get("seed")
        and a.get("scene_names") == b.get("scene_names")
        and a.get("rig_family_file") != b.get("rig_family_file")
    )


def acceptance_lines(results: dict, thresholds: dict | None = None) -> list[str]:
    """The issue's acceptance questions, one line each ("PASS" / "FAIL", "N/A" where a figure is missing or not
    finite), from the model rows ("model") of `results`, for every dataset block whose settings allow them:

    * held-out rigs (every block after the first, which is the in-distribution reference): 3-view depth MAE
      (left_lmr, else left_n3) held-out / in-distribution <= 1.25 ("held_out_ratio_max"); SGBM's same ratio is
      printed beside it (how much harder the held-out scenes are by themselves); and again against an earlier
      block of the same scenes through other rigs (the same seed and scene names, another rig family file: a
      held-out set's in-family twin), where the scenes' own difficulty cancels;
    * 3-view depth MAE below SGBM's (eye pair, mid pose) on the same scenes and targets;
    * 3-view occluded-surface MAE <= 0.7 x SGBM's;
    * left_lmr_pose_error MAE / 3-view MAE <= 1.15;
    * static_only MAE <= 1.25 x the 3-view MAE at the same head RGB-D target (`mae_depth_head_m`);
    * left_n1 -> n2 -> n3 -> n5 -> n8 (those present, at least two): none more than 0.3 mm above the one before.
    """
    limits = {**ACCEPTANCE, **(thresholds or {})}
    lines: list[str] = []

    def row(rows, setting, predictor=MODEL_NAME):
        return next((r for r in rows if r["setting"] == setting and r["predictor"] == predictor), None)

    def value(r, key):
        v = None if r is None else r.get(key)
        return float(v) if v is not None and np.isfinite(v) else None

    def check(name, ok, text):
        lines.append(f"{'N/A ' if ok is None else 'PASS' if ok else 'FAIL'} {name}: {text}")

    def mm(v):
        return "-" if v is None else f"{1000 * v:.2f} mm"

    def held_out_ratio(name, base, m, g, reference, what):
        ref_name, ref_m, ref_g = reference
        ratio = m / ref_m if m is not None and ref_m else None
        sgbm_ratio = g / ref_g if g is not None and ref_g else None
        bound = limits["held_out_ratio_max"]
        check(
            name,
            None if ratio is None else ratio <= bound,
            f"held-out / {what} ({ref_name}) 3-view ({base}) depth MAE {mm(m)} / {mm(ref_m)} = "
            f"{'-' if ratio is None else f'{ratio:.2f}'}; SGBM's {mm(g)} / {mm(ref_g)} = "
            f"{'-' if sgbm_ratio is None else f'{sgbm_ratio:.2f}'} (needs the model's ratio <= {bound:g})",
        )

    earlier: list[tuple[dict, tuple]] = []  # (meta, (name, 3-view MAE, SGBM's)) of the blocks before
    for meta, rows in dataset_blocks(results):
        name = meta["data"] if meta else "results"
        base = next((s for s in THREE_VIEW_SETTINGS if row(rows, s)), None)
        model3, sgbm3 = (row(rows, base), row(rows, base, SGBM_NAME)) if base else (None, None)
        m, g = value(model3, "mae_depth_m"), value(sgbm3, "mae_depth_m")
        if base and earlier:  # every block after the first
            held_out_ratio(name, base, m, g, earlier[0][1], "in-distribution")
            twin = next((ref for other, ref in earlier if meta and _same_scenes(other, meta)), None)
            if twin is not None:
                held_out_ratio(name, base, m, g, twin, "the same scenes through other rigs")
        earlier.append((meta or {}, (name, m, g)))
        if base and sgbm3 is not None:
            check(
                name,
                None if m is None or g is None else m < g,
                f"3-view ({base}) depth MAE {mm(m)}, SGBM {mm(g)} (needs model < SGBM)",
            )
            mo, go = value(model3, "mae_occluded_m"), value(sgbm3, "mae_occluded_m")
            k = limits["occluded_vs_sgbm"]
            check(
                name,
                None if mo is None or go is None else mo <= k * go,
                f"3-view ({base}) occluded-surface MAE {mm(mo)}, SGBM {mm(go)} (needs <= {k:g} x SGBM = "
                f"{mm(None if go is None else k * go)})",
            )
        perturbed = row(rows, "left_lmr_pose_error")
        if base and perturbed is not None:
            p = value(perturbed, "mae_depth_m")
            ratio = p / m if p is not None and m else None
            k = limits["pose_error_ratio"]
            check(
                name,
                None if ratio is None else ratio <= k,
                f"pose error {1000 * POSE_ERROR_M:g} mm / {POSE_ERROR_DEG:g} deg: depth MAE {mm(p)} / {base}'s "
                f"{mm(m)} = {'-' if ratio is None else f'{ratio:.3f}'} (needs <= {k:g})",
            )
        static = row(rows, "static_only")
        if base and static is not None:
            s, h = value(static, "mae_depth_m"), value(model3, "mae_depth_head_m")
            k = limits["static_vs_lmr"]
            check(
                name,
                None if s is None or h is None else s <= k * h,
                f"static_only depth MAE {mm(s)}, {base}'s at the same head target {mm(h)} (needs <= {k:g} x = "
                f"{mm(None if h is None else k * h)})",
            )
        counts = [(n, row(rows, f"left_n{n}")) for n in (1, 2, 3, 5, 8)]
        counts = [(n, value(r, "mae_depth_m")) for n, r in counts if r is not None]
        if len(counts) >= 2:
            tol = limits["monotone_tol_m"]
            values = [v for _, v in counts]
            ok = None
            if all(v is not None for v in values):
                ok = all(b <= a + tol for a, b in zip(values, values[1:], strict=False))
            chain = " -> ".join(f"{n}: {'-' if v is None else f'{1000 * v:.2f}'}" for n, v in counts)
            check(
                name,
                ok,
                f"more views: depth MAE (views: mm) {chain} (needs each <= the one before + {1000 * tol:g} mm)",
            )
    return lines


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
    """results.json (flat "rows" as before, plus "datasets": per dataset, per setting) and results.md."""
    results = structured(results)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(json_safe(results), indent=2, allow_nan=False))
    (out / "results.md").write_text(results_markdown(results))
