"""Training: random source eye views, one random RGB-D target camera per step, MSE + 0.1 beta loss.

Run single-process with `occupancy train --config cpu --data DIR --out RUN`, or distributed with
`torchrun --nproc_per_node=N -m occupancy_cli train ...` (gloo on CPU, nccl on GPU).
"""

from __future__ import annotations

import ctypes
import datetime
import gc
import hashlib
import json
import math
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

from occupancy.camera import Camera, in_image_mask, most_spread_views, pose_error, project_points_torch
from occupancy.config import ConfigError, ModelConfig, TrainingConfig, TrainOptions, load_config
from occupancy.data import (
    EVAL_SOURCE_SETTINGS,
    RGBD_ROLES,
    DataError,
    Scene,
    SettingUnavailable,
    load_dataset,
    setting_cameras,
)
from occupancy.evaluate import json_safe, validate
from occupancy.metrics import OBJECT_MIN_HEIGHT_M
from occupancy.model import build_model
from occupancy.model.network import OccupancyNet, SourceViews, prepare_views, read_checkpoint
from occupancy.model.renderer import NeuralField
from occupancy.model_files import ModelFileError
from occupancy.precision import autocast, resolve_precision
from occupancy.render import RaySamples, render_rays, sample_rays

CHANGE_THRESHOLD = 8  # grey levels (0..255) of |rgb - empty| that count as "changed"
CHANGE_DILATE_PX = 5
FREE_MARGIN_M = 0.0025  # ray samples this far in front of the sensor surface are labelled free
SURFACE_SHELL_M = 0.03  # ray samples this far behind an object surface are labelled occupied


def changed_mask(rgb: np.ndarray, empty: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels that differ from the empty-scene image, dilated."""
    diff = np.abs(rgb.astype(np.int16) - empty.astype(np.int16)).max(-1) > CHANGE_THRESHOLD
    kernel = np.ones((2 * CHANGE_DILATE_PX + 1,) * 2, np.uint8)
    return cv2.dilate(diff.astype(np.uint8), kernel) > 0


@dataclass(frozen=True)
class Augmentation:
    """A random variant of one training scene that keeps the rig plausible (robot side, table plane).

    mirror: the world mirrored in its y = 0 plane, every image flipped left-right;
    shift_m (3,): then the world moved by this x/y translation (z = 0), so objects sit elsewhere in the volume;
    gain (3,): every image's RGB scaled by these factors (sources, target and empty-scene image alike);
    yaw_rad: before the shift, the world turned by this angle about the z axis (the table's normal), so the
    cameras look through the volume at other angles; small angles keep them on the robot's side;
    source_scale: the source images (not the target's) shrunk by this factor and enlarged back, so they carry
    the detail of a camera with fewer pixels on the workspace.
    """

    mirror: bool = False
    shift_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    yaw_rad: float = 0.0
    source_scale: float = 1.0

    @classmethod
    def draw(cls, rng: np.random.Generator, cfg: TrainOptions, can_mirror: bool) -> Augmentation:
        """From the train config's augment_* keys; can_mirror False (distorted cameras) keeps the handedness."""
        mirror = can_mirror and bool(rng.random() < cfg.augment_mirror_probability)
        dx, dy = rng.uniform(-cfg.augment_shift_m, cfg.augment_shift_m, 2)
        g = cfg.augment_colour_gain
        gain = tuple(float(x) for x in rng.uniform(1 - g, 1 + g, 3))
        yaw_deg = cfg.augment_yaw_deg  # drawn only when on, so configs without a yaw keep their random streams
        yaw = float(np.deg2rad(rng.uniform(-yaw_deg, yaw_deg))) if yaw_deg > 0 else 0.0
        scale_min = cfg.augment_source_scale_min  # drawn only when on, as the yaw
        scale = float(rng.uniform(scale_min, 1.0)) if scale_min < 1.0 else 1.0
        return cls(mirror, (float(dx), float(dy), 0.0), gain, yaw, scale)

    def T_new_world(self) -> np.ndarray:
        """(4, 4) rigid: points of the (mirrored) scene world -> the augmented world, the yaw then the shift."""
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        T = np.eye(4)
        T[:2, :2] = [[c, -s], [s, c]]
        T[:3, 3] = self.shift_m
        return T

    def camera(self, camera: Camera) -> Camera:
        cam = camera.mirrored_y() if self.mirror else camera
        return cam.moved(self.T_new_world())

    def image(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 -> the augmented image, uint8."""
        rgb = rgb[:, ::-1] if self.mirror else rgb
        return np.clip(rgb * np.asarray(self.gain, np.float32) + 0.5, 0, 255).astype(np.uint8)

    def source_image(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 source image -> `image`, then shrunk by source_scale and enlarged back, uint8."""
        out = self.image(rgb)
        if self.source_scale >= 1.0:
            return out
        h, w = out.shape[:2]
        small = (max(round(w * self.source_scale), 1), max(round(h * self.source_scale), 1))
        return cv2.resize(cv2.resize(out, small, interpolation=cv2.INTER_AREA), (w, h), interpolation=cv2.INTER_LINEAR)

    def colours(self, rgb: torch.Tensor) -> torch.Tensor:
        """(N, 3) colours in [0, 1] -> scaled by the gain, clamped to [0, 1]."""
        return torch.clamp(rgb * torch.tensor(self.gain, dtype=rgb.dtype), 0.0, 1.0)

    def to_original(self, points_world: np.ndarray) -> np.ndarray:
        """Points (..., 3) of the augmented world -> the same points in the scene's own world frame."""
        T = self.T_new_world()
        p = (np.asarray(points_world, dtype=np.float64) - T[:3, 3]) @ T[:3, :3]
        return p * np.array([1.0, -1.0, 1.0]) if self.mirror else p

    def pixels(self, uv: np.ndarray, width: int) -> np.ndarray:
        """Pixel centres (N, 2) of the original image -> the same pixels of the augmented image."""
        if not self.mirror:
            return uv
        out = uv.copy()
        out[:, 0] = width - 1 - uv[:, 0]
        return out


@dataclass
class TrainBatch:
    source_names: list[str]
    target_name: str
    scene: Scene
    augmentation: Augmentation = Augmentation()
    source_pose_errors: list[np.ndarray] | None = None  # per source view, T_cam_cam_err (4, 4); None: exact poses
    anchored: bool = False  # the anchor term applies: an anchor scene, one of the --init model's settings


class TrainSampler:
    """Draws (scene, source views, target camera, rays) per step from its own RNG."""

    def __init__(
        self,
        scenes: list[Scene],
        options: TrainOptions,
        seed: int,
        augment: bool = True,
        anchor_scenes: frozenset[str] = frozenset(),
        workspace_centre: np.ndarray | None = None,
    ):
        """options: the train config. Its eval_setting_shares give the share of steps whose source views are each
        evaluation setting (TRAIN_SETTINGS); the other steps draw 1..max_source_views views from its source_pool.
        With served_views, a step keeps at most that many of its views, those the engine would build a scene from:
        spread out the most around workspace_centre (3,) (m, world; the model's box centre, as the engine's; None:
        each scene's own box centre).
        Source poses get its augment_pose_error_* on augment_pose_error_share of the steps; with `augment`, each
        step also draws an Augmentation from its augment_* keys. anchor_scenes: the folders (str) of the scenes
        whose steps with one of EVAL_SOURCE_SETTINGS are `anchored`: those at exact poses, and with
        anchor_pose_error also those with the calibration error."""
        shares = options.eval_setting_shares
        if shares.get("static_only"):
            for scene in scenes:
                if not scene.find("static_rgbd"):
                    raise DataError(
                        scene.root / "cameras.json",
                        "train.eval_setting_shares.static_only: this scene has no static camera to be the sources",
                    )
        self.settings = list(shares)
        self.setting_bounds = np.cumsum(list(shares.values()))
        self.scenes = scenes
        self.options = options
        self.augment = augment
        self.anchor_scenes = anchor_scenes
        self.workspace_centre = workspace_centre
        self.rng = np.random.default_rng(seed)
        self.masks: dict[tuple[str, str], np.ndarray] = {}
        self.sensors: dict[str, DepthSensors] = {}

    def depth_sensors(self, scene: Scene) -> DepthSensors:
        """The scene's RGB-D cameras (head at every pose, static) as `DepthSensors`, built once per scene."""
        key = str(scene.root)
        if key not in self.sensors:
            self.sensors[key] = DepthSensors.from_scene(scene)
        return self.sensors[key]

    def draw(self) -> TrainBatch:
        scene = self.scenes[self.rng.integers(len(self.scenes))]
        r = self.rng.random()
        index = int(np.searchsorted(self.setting_bounds, r, side="right"))
        setting = self.settings[index] if index < len(self.settings) else None
        if self.options.source_pool == "any":  # the target first: an RGB-D camera, then sources from the others
            targets = scene.find("head_rgbd") + scene.find("static_rgbd")
            target = str(targets[self.rng.integers(len(targets))])
        sources = None
        if setting == "static_only" and not scene.find("head_rgbd"):
            setting = None  # its target is a head RGB-D camera, which this rig has not
        if setting is not None:
            try:
                sources = setting_cameras(scene, setting)
            except SettingUnavailable:  # a scene without the setting's cameras: a step as the other steps draw
                setting = None
        if sources is None and self.options.source_pool == "any":
            sources = self._any_sources(scene, target)
        elif sources is None:
            eyes = scene.find("eye_left") + scene.find("eye_right")
            k = int(self.rng.integers(1, self.options.max_source_views + 1))
            sources = [eyes[i] for i in self.rng.choice(len(eyes), size=k, replace=False)]
        if setting == "static_only":  # the static cameras are the sources: a head target
            heads = scene.find("head_rgbd")
            target = str(heads[self.rng.integers(len(heads))])
        elif self.options.source_pool != "any":
            rgbd = (["head"] if scene.find("head_rgbd") else []) + scene.find("static_rgbd")
            pick = rgbd[self.rng.integers(len(rgbd))]
            target = str(self.rng.choice(scene.find("head_rgbd")) if pick == "head" else pick)
        served = self.options.served_views
        if served and len(sources) > served:
            centre = scene.grid.centre if self.workspace_centre is None else self.workspace_centre
            sources = [sources[i] for i in most_spread_views([scene.camera(n) for n in sources], centre, served)]
        errors = None
        max_m, max_deg = self.options.augment_pose_error_m, self.options.augment_pose_error_deg
        share = self.options.augment_pose_error_share
        if (max_m > 0 or max_deg > 0) and (share == 1.0 or self.rng.random() < share):
            errors = [pose_error(self.rng, self.rng.uniform(0, max_m), self.rng.uniform(0, max_deg)) for _ in sources]
        anchored = (
            setting in EVAL_SOURCE_SETTINGS
            and (errors is None or self.options.anchor_pose_error)
            and str(scene.root) in self.anchor_scenes
        )
        if not self.augment:
            return TrainBatch(sources, target, scene, source_pose_errors=errors, anchored=anchored)
        undistorted = all(scene.camera(n).distortion is None for n in [*sources, target])
        augmentation = Augmentation.draw(self.rng, self.options, undistorted)
        return TrainBatch(sources, target, scene, augmentation, errors, anchored)

    def _any_sources(self, scene: Scene, target: str) -> list[str]:
        """1..max_source_views colour views from any cameras of the scene but `target` (eyes, head RGB-D colour,
        static colour); with probability source_same_camera_share, one head camera at that many head poses."""
        k = int(self.rng.integers(1, self.options.max_source_views + 1))
        if self.rng.random() < self.options.source_same_camera_share:
            role = ("eye_left", "eye_right", "head_rgbd")[self.rng.integers(3)]
            names = [n for n in scene.find(role) if n != target]
        else:
            names = [n for n in scene.cameras if n != target]
        return [names[i] for i in self.rng.choice(len(names), size=min(k, len(names)), replace=False)]

    def rays(self, batch: TrainBatch, count: int, changed_fraction: float) -> np.ndarray:
        """Pixel centres (count, 2) of the target camera: `changed_fraction` from changed pixels, rest uniform."""
        key = (str(batch.scene.root), batch.target_name)
        if key not in self.masks:
            self.masks[key] = changed_mask(batch.scene.rgb(batch.target_name), batch.scene.empty(batch.target_name))
        mask = self.masks[key]
        h, w = mask.shape
        n_changed = int(round(count * changed_fraction))
        changed = np.flatnonzero(mask)
        if len(changed) == 0:
            n_changed = 0
        idx = np.concatenate(
            [
                self.rng.choice(changed, n_changed) if n_changed else np.empty(0, np.int64),
                self.rng.integers(0, h * w, count - n_changed),
            ]
        )
        return np.stack([idx % w, idx // w], axis=1).astype(np.float64)


def _sensor_surface(
    t_surface: np.ndarray, surface_z: np.ndarray, object_min_z: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """(R, 1) distance to the sensor's surface (-inf where it has none) and (R, 1) bool: that surface is an object."""
    t_s = torch.from_numpy(np.nan_to_num(t_surface, nan=-np.inf)).float()[:, None]
    has_object = torch.from_numpy(np.isfinite(t_surface) & (np.nan_to_num(surface_z) >= object_min_z))[:, None]
    return t_s, has_object


def depth_labels(
    samples: RaySamples, t_surface: np.ndarray, surface_z: np.ndarray, object_min_z: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Free / occupied labels (R, S) bool of the ray samples from the target's sensor depth.

    t_surface (R,): distance (m) along each ray to the sensor's surface point, NaN where the sensor has none;
    surface_z (R,): its world height. Samples more than FREE_MARGIN_M in front of the surface are free; samples
    within SURFACE_SHELL_M behind it are occupied where the surface is an object (z >= object_min_z), not the table.
    Space further behind a surface is unseen by the target and gets no label.
    """
    t_s, has_object = _sensor_surface(t_surface, surface_z, object_min_z)
    free = samples.valid & (samples.t < t_s - FREE_MARGIN_M)
    occupied = samples.valid & has_object & (samples.t >= t_s) & (samples.t < t_s + SURFACE_SHELL_M)
    return free, occupied


def termination_window(
    samples: RaySamples, t_surface: np.ndarray, surface_z: np.ndarray, object_min_z: float, half_width_m: float
) -> torch.Tensor:
    """(R, S) bool: the samples within half_width_m of the sensor's surface along rays whose surface is an object."""
    t_s, has_object = _sensor_surface(t_surface, surface_z, object_min_z)
    return samples.valid & has_object & ((samples.t - t_s).abs() <= half_width_m)


def termination_nll(alpha: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
    """-mean log(termination mass in `window`) over the rays (R,) with any window sample.

    alpha, window: (R, S). The termination weights alpha_i T_i (T: transmittance before sample i) say where a ray
    stops; their sum over the samples near the sensor's surface is the chance that it stops there. Fog in front of
    the surface lowers it, which the free-space term alone barely charges (sigma ~ alpha for small alpha), and
    which the D rule (cumulative alpha >= 0.5) turns into depth in front of the surface.
    """
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha[:, :-1] + 1e-10], dim=1), dim=1)
    rays = window.any(dim=1)
    mass = (alpha * trans * window)[rays].sum(dim=1)
    return -torch.log(mass + 1e-4).mean()


@dataclass(frozen=True)
class DepthSensors:
    """A scene's C RGB-D cameras, prepared for `fused_depth_labels`; images padded to the largest (H, W).

    projection (C, 3, 4) float32: P = K [R | t]; image_size (C, 2): (width, height) in pixels;
    depth_m (C, H, W) float32: each sensor's z-depth, inf where it has no return;
    object_depth_m (C, H, W) float32: the z-depth where the surface is an object (inside the workspace, at least
    object_min_z above the table), inf elsewhere.
    """

    projection: torch.Tensor
    image_size: torch.Tensor
    depth_m: torch.Tensor
    object_depth_m: torch.Tensor

    @classmethod
    def from_scene(cls, scene: Scene, object_min_z: float = OBJECT_MIN_HEIGHT_M) -> DepthSensors:
        """Every RGB-D camera of the scene (head at every pose, static)."""
        names = [n for n, c in scene.cameras.items() if c.role in RGBD_ROLES]
        cams = [scene.camera(n) for n in names]
        distorted = [n for n, cam in zip(names, cams, strict=True) if cam.distortion is not None]
        if distorted:
            raise DataError(scene.root / "cameras.json", f"{distorted[0]}: fused depth labels need undistorted depth")
        h, w = max(c.height for c in cams), max(c.width for c in cams)
        sensed = np.full((len(cams), h, w), np.inf, np.float32)
        on_object = np.full((len(cams), h, w), np.inf, np.float32)
        for i, (n, cam) in enumerate(zip(names, cams, strict=True)):
            depth = scene.depth(n)
            surface = cam.backproject(cam.pixel_grid(), np.nan_to_num(depth.reshape(-1), nan=0.0))
            is_object = np.isfinite(depth.reshape(-1)) & scene.grid.contains(surface) & (surface[:, 2] >= object_min_z)
            sensed[i, : cam.height, : cam.width] = np.where(np.isfinite(depth), depth, np.inf)
            on_object[i, : cam.height, : cam.width] = np.where(is_object.reshape(depth.shape), depth, np.inf)
        return cls(
            torch.from_numpy(np.stack([c.projection_matrix for c in cams]).astype(np.float32)),
            torch.tensor([[c.width, c.height] for c in cams]),
            torch.from_numpy(sensed),
            torch.from_numpy(on_object),
        )


def fused_depth_labels(points_world: torch.Tensor, sensors: DepthSensors) -> tuple[torch.Tensor, torch.Tensor]:
    """Free / occupied labels (N,) bool of world points (N, 3) float32 from all of a scene's depth sensors at once.

    Free: some sensor sees the point more than FREE_MARGIN_M (in z) in front of its surface at the nearest pixel
    (a 3x3 minimum of the depth, tried against carving at silhouettes, grew every object by a pixel's halo in
    every sensor and overruled what the target itself sees free).
    Occupied: no sensor sees it free, and some sensor sees it behind an object surface: the visual hull of the
    depth maps, with no limit on the depth behind a surface. Unlike `depth_labels` (one target camera), a point
    behind an object from one camera but seen free by another is free, so objects do not grow a shell behind
    their far side.
    """
    uv, z = project_points_torch(points_world, sensors.projection)
    inside = in_image_mask(uv, z, sensors.image_size)
    c, h, w = sensors.depth_m.shape
    u = uv[..., 0].round().clamp(0, w - 1).long()
    v = uv[..., 1].round().clamp(0, h - 1).long()
    flat = (torch.arange(c)[:, None] * h + v) * w + u
    free = (inside & (z < sensors.depth_m.reshape(-1)[flat] - FREE_MARGIN_M)).any(0)
    behind = (inside & (z >= sensors.object_depth_m.reshape(-1)[flat])).any(0)
    return free, behind & ~free


class RenderLoss(nn.Module):
    """Wraps the network so DistributedDataParallel sees one forward: views + rays -> loss terms.

    loss = MSE(rgb) + beta_weight * mean(alpha (1 - alpha)) + depth_weight * depth term, where the depth term is
    the binary cross-entropy of alpha against `depth_labels`, averaged over all labelled samples: sigma
    (= -log(1 - alpha)) at free ones, occupied_weight * -log(alpha) at occupied ones. One mean over both classes
    keeps alpha close to calibrated; a mean per class would weight each rare occupied sample ~50x and inflate the
    objects. occupied_weight > 1 tilts uncertain space (silhouettes, hidden backs) towards occupied: alpha
    settles at w p / (w p + 1 - p) for an occupied share p. depth_weight 0 is the paper's RGB-only loss.
    termination_weight adds `termination_nll` to the depth term, over the rays whose sensor surface is an object,
    with `window` (R, S) the samples within termination_window_m of that surface (`termination_window`).
    anchor_weight adds the mean binary cross-entropy of alpha against `anchor_alpha` (R, S), another model's
    alpha at the same samples, over the valid samples: a fine-tune keeps that model's answers where it is given.
    """

    def __init__(
        self,
        net: OccupancyNet,
        beta_weight: float,
        depth_weight: float,
        occupied_weight: float = 1.0,
        termination_weight: float = 0.0,
        anchor_weight: float = 0.0,
    ):
        super().__init__()
        self.net = net
        self.anchor_weight = anchor_weight
        self.beta_weight = beta_weight
        self.depth_weight = depth_weight
        self.occupied_weight = occupied_weight
        self.termination_weight = termination_weight

    def forward(self, views, samples, dirs, background, target, free, occupied, window=None, anchor_alpha=None):
        volume = self.net.encode_volume(views)
        out = render_rays(self.net, volume, samples, dirs, background, views)
        mse = torch.mean((out["rgb"] - target) ** 2)
        a = out["alpha"][samples.valid]
        beta = torch.mean(a * (1.0 - a)) if a.numel() else mse * 0.0
        labelled = int(free.sum()) + int(occupied.sum())
        depth = mse * 0.0
        if labelled:
            bce = out["sigma"][free].sum() - self.occupied_weight * torch.log(out["alpha"][occupied] + 1e-6).sum()
            depth = bce / labelled
        if self.termination_weight and window is not None and bool(window.any()):
            depth = depth + self.termination_weight * termination_nll(out["alpha"].float(), window)
        loss = mse + self.beta_weight * beta + self.depth_weight * depth
        if self.anchor_weight and anchor_alpha is not None and a.numel():
            a_ref = anchor_alpha[samples.valid]
            bce = -a_ref * torch.log(a + 1e-6) + (1.0 - a_ref) * out["sigma"][samples.valid]
            loss = loss + self.anchor_weight * bce.mean()
        return loss, mse, beta, depth


def step_views(batch: TrainBatch, net: OccupancyNet, exact_poses: bool = False) -> SourceViews:
    """The step's source views at the network's input size, with the step's calibration error unless
    `exact_poses`."""
    scene, aug = batch.scene, batch.augmentation
    cameras = [scene.camera(n) for n in batch.source_names]
    if batch.source_pose_errors is not None and not exact_poses:
        cameras = [c.perturbed(e) for c, e in zip(cameras, batch.source_pose_errors, strict=True)]
    images = [aug.source_image(scene.rgb(n)) for n in batch.source_names]
    cfg = net.config
    cameras = [aug.camera(c) for c in cameras]
    return prepare_views(cameras, images, cfg.image_width, cfg.image_height, net.grid)


def prepare_batch(batch: TrainBatch, sampler: TrainSampler, cfg: TrainOptions, net: OccupancyNet, gen: torch.Generator):
    """Source views, ray samples, ray directions, background and target colours (R, 3) and the free / occupied
    sample labels (R, S) of one step."""
    mcfg = net.config
    scene, aug = batch.scene, batch.augmentation
    views = step_views(batch, net)
    uv = sampler.rays(batch, cfg.rays_per_step, cfg.changed_ray_fraction)
    cam = aug.camera(scene.camera(batch.target_name))
    origins, dirs, z_scale = cam.rays(aug.pixels(uv, cam.width))
    samples = sample_rays(origins, dirs, net.grid, mcfg.sample_spacing, jitter=gen)
    ui, vi = uv[:, 0].astype(int), uv[:, 1].astype(int)
    target = aug.colours(torch.from_numpy(scene.rgb(batch.target_name)[vi, ui]).float() / 255.0)
    background = aug.colours(torch.from_numpy(scene.empty(batch.target_name)[vi, ui]).float() / 255.0)
    t_surface = scene.depth(batch.target_name)[vi, ui].astype(np.float64) / z_scale
    surface_z = origins[:, 2] + np.nan_to_num(t_surface) * dirs[:, 2]
    if cfg.depth_labels == "fused":
        points = torch.from_numpy(aug.to_original(samples.points[samples.valid].numpy()).astype(np.float32))
        free_v, occupied_v = fused_depth_labels(points, sampler.depth_sensors(scene))
        free = torch.zeros_like(samples.valid)
        occupied = torch.zeros_like(samples.valid)
        free[samples.valid] = free_v
        occupied[samples.valid] = occupied_v
    else:
        free, occupied = depth_labels(samples, t_surface, surface_z, OBJECT_MIN_HEIGHT_M)
    window = None  # only the termination term reads it
    if cfg.termination_weight:
        window = termination_window(samples, t_surface, surface_z, OBJECT_MIN_HEIGHT_M, cfg.termination_window_m)
    return views, samples, dirs, background, target, free, occupied, window


def batch_to(inputs: tuple, device: torch.device) -> tuple:
    """`prepare_batch`'s tuple with every part on `device` (ray directions as a float32 tensor)."""
    views, samples, dirs, *tensors = inputs
    dirs = torch.as_tensor(dirs, dtype=torch.float32)
    moved = [None if t is None else t.to(device, non_blocking=True) for t in (dirs, *tensors)]
    return (views.to(device), samples.to(device), *moved)


def lr_at(step: int, cfg: TrainOptions) -> float:
    """Cosine decay from lr to lr * lr_final_fraction over the config's steps."""
    frac = min(step / max(cfg.steps, 1), 1.0)
    lo = cfg.lr * cfg.lr_final_fraction
    return lo + 0.5 * (cfg.lr - lo) * (1 + math.cos(math.pi * frac))


DDP_TIMEOUT = datetime.timedelta(hours=1)


def _dist_setup(requested: str) -> tuple[int, int, torch.device]:
    """rank, world size and this rank's device for train.device `requested`: auto takes CUDA where torch sees a
    GPU, else the CPU. Under torchrun, CUDA ranks use nccl on GPU LOCAL_RANK, CPU ranks gloo."""
    if requested == "cuda" and not torch.cuda.is_available():
        raise ConfigError(None, [("train.device", "cuda was asked for, but torch sees no CUDA device")])
    cuda = requested == "cuda" or (requested == "auto" and torch.cuda.is_available())
    local_rank = int(os.environ.get("LOCAL_RANK", 0))
    device = torch.device(f"cuda:{local_rank}") if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
        torch.backends.cudnn.benchmark = True  # fixed shapes but for the view count (1..max_source_views)
    if "RANK" not in os.environ:
        return 0, 1, device
    # rank 0 validates on the CPU while the others wait in their next collective: minutes for a 1 cm model
    dist.init_process_group("nccl" if cuda else "gloo", timeout=DDP_TIMEOUT)
    return dist.get_rank(), dist.get_world_size(), device


TRIM_EVERY = 50


def _finite_on_all_ranks(loss: torch.Tensor, params: list[nn.Parameter], world: int, device: torch.device) -> bool:
    """True when the loss and the gradients of `params` are finite on every rank (one all-reduce under DDP, so all
    ranks decide alike)."""
    grads = [p.grad for p in params if p.grad is not None]
    finite = bool(torch.isfinite(loss.detach())) and bool(torch.isfinite(torch.nn.utils.get_total_norm(grads)))
    bad = torch.tensor([0.0 if finite else 1.0], device=device)
    if world > 1:
        dist.all_reduce(bad)
    return bad.item() == 0.0


def release_free_memory() -> None:
    """Return freed heap pages to the OS (glibc): without it, tensors of a different size every step fragment the
    heap and the resident size grows by megabytes per step."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except OSError:
        pass


def validation_model(net: OccupancyNet, precision: str, requested: str) -> tuple[OccupancyNet, str]:
    """The network and precision that validation runs (the evaluation code runs on the CPU): `net` itself with
    the training precision on the CPU, else a CPU copy with train.precision (`requested`) resolved for the CPU."""
    cpu = torch.device("cpu")
    if next(net.parameters()).device == cpu:
        return net, precision
    cpu_net = build_model(net.config)
    cpu_net.load_state_dict({k: v.detach().to(cpu) for k, v in net.state_dict().items()})
    return cpu_net, resolve_precision(requested, cpu)


def weights_digest(net: nn.Module) -> str:
    """sha256 of all parameters' bytes: equal on every rank after a correct DDP run."""
    h = hashlib.sha256()
    for p in net.state_dict().values():
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


class WeightAverage:
    """Exponential moving average of a network's weights, updated after every optimiser step.

    decay: the weight of the old average per step (0 turns averaging off: `net` is the model that validation and
    model.pt read). Every DDP rank holds identical weights, so every rank's average is identical too.
    """

    def __init__(self, net: OccupancyNet, decay: float):
        self.decay = decay
        self.net = net
        self.avg = None
        if decay:
            ema = torch.optim.swa_utils.get_ema_multi_avg_fn(decay)
            self.avg = torch.optim.swa_utils.AveragedModel(net, multi_avg_fn=ema, use_buffers=True)

    def update(self) -> None:
        if self.avg is not None:
            self.avg.update_parameters(self.net)

    @property
    def model(self) -> OccupancyNet:
        """The network that validation and model.pt read: the average, or the trained weights without one."""
        return self.avg.module if self.avg is not None else self.net

    def state_dict(self) -> dict | None:
        return self.avg.state_dict() if self.avg is not None else None

    def load_state_dict(self, state: dict | None) -> None:
        if self.avg is not None and state is not None:
            self.avg.load_state_dict(state)


def rng_states(sampler: TrainSampler, jitter: torch.Generator, world: int) -> list[dict]:
    """Every rank's training RNG states (batch sampler, ray jitter, torch's global RNG), in rank order. Saved in
    checkpoint.pt, so that a resumed run draws the batches the unbroken run would have. A collective with world > 1:
    every rank calls it."""
    state = {"sampler": sampler.rng.bit_generator.state, "jitter": jitter.get_state(), "torch": torch.get_rng_state()}
    if world == 1:
        return [state]
    states: list[dict | None] = [None] * world
    dist.all_gather_object(states, state)
    return states


def save_checkpoint(
    path: Path, net: OccupancyNet, opt, step: int, cfg: TrainingConfig, extra: dict | None = None
) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            "model": net.state_dict(),
            "optimizer": opt.state_dict() if opt is not None else None,
            "step": step,
            "model_config": net.config.to_dict(),
            "config": cfg.to_dict(),
            **(extra or {}),
        },
        tmp,
    )
    tmp.replace(path)


WIDENABLE_MODEL_KEYS = ("point_colour_patch_px", "point_colour_view_share")
# the model image size: no weight depends on it (the encoder is convolutional, the projections are scaled to it)
WEIGHT_FREE_MODEL_KEYS = ("image_width", "image_height")
# the encoder's architecture: the anchor model may read the images with another encoder than the run's model
ENCODER_MODEL_KEYS = ("encoder_channels", "encoder_strides")


def anchor_teacher(path: str, config: ModelConfig) -> OccupancyNet:
    """The frozen model of a model file whose alpha the anchor term fits (`--anchor-model`). Its model config must
    equal `config` but for the encoder (`ENCODER_MODEL_KEYS`): it answers at the run's rays, samples and images."""
    try:
        ckpt = read_checkpoint(path)
        src = ModelConfig.from_dict(ckpt["model_config"])
    except (ModelFileError, ConfigError) as err:
        raise DataError(path, f"--anchor-model is not a model file of this project: {err}") from None
    state = ckpt["model"]
    if src.model_copy(update={k: getattr(config, k) for k in ENCODER_MODEL_KEYS}) != config:
        raise DataError(
            path, "--anchor-model holds a model of another model config than --config's but for the encoder"
        )
    teacher = build_model(src)
    teacher.load_state_dict(state)
    return teacher.requires_grad_(False)


def widened_state(init_ckpt: dict, config: ModelConfig, path: str) -> dict:
    """The state dict of a model file for a model of `config`: as it is where the model configs are equal but for
    the image size (`WEIGHT_FREE_MODEL_KEYS`: fine-tuning at another resolution); where they differ only in the
    renderer's point colour inputs (`WIDENABLE_MODEL_KEYS`, both with `point_colours`),
    the first MLP layer's weight columns are moved to their inputs' places (by `NeuralField.mlp_input_names`) and
    new inputs get zero weights, so the model starts as the same function of its old inputs."""
    try:
        src = ModelConfig.from_dict(init_ckpt["model_config"])
        state = dict(init_ckpt["model"])
    except (KeyError, TypeError, ConfigError) as err:
        raise DataError(path, f"--init is not a model file of this project: {err}") from None
    src = src.model_copy(update={k: getattr(config, k) for k in WEIGHT_FREE_MODEL_KEYS})
    if src == config:
        return state
    same_otherwise = {**src.to_dict(), **{k: getattr(config, k) for k in WIDENABLE_MODEL_KEYS}} == config.to_dict()
    if not (same_otherwise and src.point_colours and config.point_colours):
        raise DataError(path, "--init holds a model of another model config than --config's")
    src_names, dst_names = NeuralField.mlp_input_names(src), NeuralField.mlp_input_names(config)
    if not set(src_names) <= set(dst_names):
        raise DataError(path, "--init reads point colours that --config's model does not: it cannot be widened")
    key = "field.mlp.trunk.0.weight"
    weight = state[key].new_zeros(state[key].shape[0], len(dst_names))
    weight[:, [dst_names.index(n) for n in src_names]] = state[key]
    state[key] = weight
    return state


def train(
    config: str,
    data: str | Sequence[str],
    out: str,
    steps: int | None = None,
    train_scenes: int | None = None,
    precision: str | None = None,
    threads: int | None = None,
    progress: bool = True,
    val: str | None = None,
    init: str | None = None,
    device: str | None = None,
    anchor: str | Path | list | None = None,
    anchor_model: str | None = None,
) -> Path:
    """Train (or resume) a model; returns the path of RUN/model.pt.

    config: a training config file or shipped name (`occupancy.config.load_config`). steps, train_scenes,
    precision, threads and device override its train.* keys (None: the config's) and are validated as the
    file's keys are; an error names the key and "command line".

    data: one dataset folder, or several whose train splits are joined in the order given (train_scenes then
    keeps the first N of the joined list).

    init: a model or checkpoint file whose weights start a fresh run (fine-tuning with a new optimiser and
    schedule); ignored when RUN holds a checkpoint to resume. Its model config must equal this config's but for the
    image size, or differ only in the point colours the renderer reads (`widened_state`).

    val: a separate dataset folder (every scene in its split.json). Every `val_every` steps the model's depth MAE
    on it (left eye, L+M+R poses) is logged, the best checkpoint is kept as RUN/best.pt, and model.pt is that
    checkpoint. Without it, model.pt is the last step.

    device (train.device): auto takes CUDA where torch sees a GPU, else the CPU. Batches are drawn on the CPU and
    moved there; validation runs on the CPU.

    anchor: datasets among `data` whose steps with an evaluation setting at exact poses also fit the --init
    model's alpha (train.anchor_weight; both or neither).

    anchor_model: a model file whose alpha the anchor term fits instead of the --init model's (`anchor_teacher`:
    the run's model config but for the encoder), e.g. the model whose encoder a lighter one replaces.
    """
    data_dirs = [data] if isinstance(data, (str, Path)) else list(data)
    if not data_dirs:
        raise ValueError("data: no training dataset given")
    resolved = [Path(d).resolve() for d in data_dirs]
    for i, d in enumerate(resolved):
        if d in resolved[:i]:
            raise DataError(data_dirs[i], "given twice as a training dataset")
    if val is not None and Path(val).resolve() in resolved:
        raise DataError(val, "--val is a training dataset itself; give a separate validation dataset")
    anchor_list = [] if anchor is None else [anchor] if isinstance(anchor, (str, Path)) else list(anchor)
    anchor_dirs = {Path(d).resolve() for d in anchor_list}
    for d in anchor_list:
        if Path(d).resolve() not in resolved:
            raise DataError(d, "--anchor: not one of the --data datasets")
    options = dict(steps=steps, train_scenes=train_scenes, precision=precision, threads=threads, device=device)
    overrides = {k: v for k, v in options.items() if v is not None}
    cfg = load_config(config).updated({"train": overrides}, "command line")
    tcfg = cfg.train
    if bool(tcfg.anchor_weight) != bool(anchor_list):
        raise ConfigError(None, [("train.anchor_weight", "an anchor term needs both anchor_weight > 0 and --anchor")])
    if tcfg.anchor_pose_error and not tcfg.anchor_weight:
        raise ConfigError(None, [("train.anchor_pose_error", "applies to the anchor term; set anchor_weight > 0")])
    if anchor_list and init is None and anchor_model is None:
        raise DataError(anchor_list[0], "--anchor: the anchor is the --init model; give --init or --anchor-model")
    if anchor_model is not None and not anchor_list:
        raise DataError(anchor_model, "--anchor-model: the anchor term applies to --anchor datasets; give --anchor")
    rank, world, device = _dist_setup(tcfg.device)
    if tcfg.threads:
        torch.set_num_threads(tcfg.threads)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(tcfg.seed)
    torch.set_flush_denormal(True)  # denormal floats make CPU kernels many times slower late in training
    mcfg = ModelConfig.from_config(cfg)
    net = build_model(mcfg).to(device)
    params = list(net.parameters())
    opt = torch.optim.Adam(params, lr=tcfg.lr, fused=True)
    ckpt_path = out_dir / "checkpoint.pt"
    init_info = None
    if init is not None:
        init_ckpt = read_checkpoint(init)
        init_size = [init_ckpt.get("model_config", {}).get(k) for k in WEIGHT_FREE_MODEL_KEYS]
        if anchor_list and anchor_model is None and init_size != [getattr(mcfg, k) for k in WEIGHT_FREE_MODEL_KEYS]:
            raise DataError(
                init, "--anchor fits the --init model's answers at its own image size: give --config that size"
            )
        init_ckpt["model"] = widened_state(init_ckpt, mcfg, init)
        init_info = {"path": str(init), "trained_steps": init_ckpt.get("trained_steps", init_ckpt.get("step"))}
    start = 0
    best = {"step": None, "mae_depth_m": math.inf}
    if ckpt_path.exists():
        # on the CPU: the RNG states must stay CPU tensors; load_state_dict copies weights and Adam's state over
        ckpt = read_checkpoint(ckpt_path)
        net.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        start = ckpt["step"]
        best = ckpt.get("best_val", best)
    elif init is not None:
        net.load_state_dict(init_ckpt["model"])
    average = WeightAverage(net, tcfg.ema_decay)
    if ckpt_path.exists():
        average.load_state_dict(ckpt.get("weight_average"))
    prec = resolve_precision(tcfg.precision, device)
    model = RenderLoss(
        net,
        tcfg.beta_weight,
        tcfg.depth_weight,
        tcfg.depth_occupied_weight,
        tcfg.termination_weight,
        tcfg.anchor_weight,
    )
    teacher = None
    if anchor_model is not None:
        teacher = anchor_teacher(anchor_model, mcfg).to(device)
    elif tcfg.anchor_weight:
        teacher = build_model(mcfg).to(device)
        teacher.load_state_dict(init_ckpt["model"])
        teacher.requires_grad_(False)
    if world > 1:
        model = nn.parallel.DistributedDataParallel(model)
    limit = tcfg.train_scenes
    scenes: list[Scene] = []
    anchor_scenes: set[str] = set()
    for d in data_dirs:
        if limit is not None and len(scenes) >= limit:
            break
        loaded = load_dataset(d, "train", limit=None if limit is None else limit - len(scenes))
        scenes += loaded
        if Path(d).resolve() in anchor_dirs:
            anchor_scenes |= {str(sc.root) for sc in loaded}
    val_scenes = load_dataset(val, "all") if val is not None and rank == 0 else []
    sampler = TrainSampler(
        scenes,
        tcfg,
        tcfg.seed * 1000 + rank + 7919 * start,
        anchor_scenes=frozenset(anchor_scenes),
        workspace_centre=net.grid.centre,
    )
    gen = torch.Generator().manual_seed(tcfg.seed * 1000 + rank + 7919 * start)
    saved_rngs = ckpt.get("rng_per_rank") if ckpt_path.exists() else None
    if saved_rngs is not None and len(saved_rngs) == world:
        # else (a checkpoint from before these were saved, or another world size) the seeds above, from the step
        sampler.rng.bit_generator.state = saved_rngs[rank]["sampler"]
        gen.set_state(saved_rngs[rank]["jitter"])
        torch.set_rng_state(saved_rngs[rank]["torch"])
    if rank == 0:
        (out_dir / "config.json").write_text(
            json.dumps(
                {
                    **cfg.to_dict(),
                    "resolved_precision": prec,
                    "train_scene_count": len(scenes),
                    "train_data": [str(d) for d in data_dirs],
                    "anchor_data": [str(d) for d in anchor_list],
                    "anchor_model": anchor_model,
                    "init": init_info,
                },
                indent=2,
            )
        )
    info = {
        "init": init_info,
        "precision": prec,
        "train_scene_count": len(scenes),
        "trained_steps": tcfg.steps,
        "val_scene_count": len(val_scenes),
    }
    log = open(out_dir / "log.jsonl", "a") if rank == 0 else None  # noqa: SIM115 - closed below
    bar = tqdm(range(start, tcfg.steps), initial=start, total=tcfg.steps, disable=rank != 0 or not progress)

    def save_resume_point(steps_done: int) -> None:
        """checkpoint.pt after `steps_done` steps: weights, optimiser, best validation, average, RNG states."""
        rngs = rng_states(sampler, gen, world)
        if rank == 0:
            extra = {"best_val": best, "weight_average": average.state_dict(), "rng_per_rank": rngs}
            save_checkpoint(ckpt_path, net, opt, steps_done, cfg, extra)

    t0 = time.time()
    fp32_retries = 0
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, tcfg)
        batch = sampler.draw()
        inputs = batch_to(prepare_batch(batch, sampler, tcfg, net, gen), device)
        if teacher is not None and batch.anchored:
            views, samples, dirs, background = inputs[:4]
            if batch.source_pose_errors is not None:  # the teacher's answer from the exact poses
                views = step_views(batch, net, exact_poses=True).to(device)
            with torch.no_grad(), autocast(prec, device):
                volume = teacher.encode_volume(views)
                anchor_alpha = render_rays(teacher, volume, samples, dirs, background, views)["alpha"].float()
            inputs = (*inputs, anchor_alpha)
        with autocast(prec, device):
            loss, mse, beta, depth = model(*inputs)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if prec == "bf16" and not _finite_on_all_ranks(loss, params, world, device):
            # torch 2.13's bf16 CPU kernels now and then return NaN, in a U-Net output or only in the backward pass
            # (a few first steps of the tiny config); the step is redone in fp32 rather than let NaN into the weights
            opt.zero_grad(set_to_none=True)
            loss, mse, beta, depth = model(*inputs)
            loss.backward()
            fp32_retries += 1
            if not _finite_on_all_ranks(loss, params, world, device):
                raise FloatingPointError(f"step {step + 1}: the loss or its gradients are not finite in fp32 either")
        opt.step()
        average.update()
        if (step + 1) % TRIM_EVERY == 0:
            release_free_memory()
        psnr = -10.0 * math.log10(max(mse.item(), 1e-10))
        if rank == 0:
            bar.set_postfix(loss=f"{loss.item():.4f}", psnr=f"{psnr:.2f}")
            if (step + 1) % tcfg.log_every == 0 or step + 1 == tcfg.steps:
                log.write(
                    json.dumps(
                        {
                            "step": step + 1,
                            "loss": loss.item(),
                            "mse": mse.item(),
                            "beta": beta.item(),
                            "depth": depth.item(),
                            "psnr": psnr,
                            "lr": opt.param_groups[0]["lr"],
                            "views": len(inputs[0].cameras),
                            "fp32_retries": fp32_retries,
                            "elapsed_s": time.time() - t0,
                        }
                    )
                    + "\n"
                )
                log.flush()
            if val_scenes and ((step + 1) % tcfg.val_every == 0 or step + 1 == tcfg.steps):
                val_net, val_precision = validation_model(average.model, prec, tcfg.precision)
                figures = json_safe(validate(val_net, val_scenes, val_precision))
                log.write(json.dumps({"event": "val", "step": step + 1, **figures}) + "\n")
                log.flush()
                if figures["mae_depth_m"] is not None and figures["mae_depth_m"] < best["mae_depth_m"]:
                    best = {"step": step + 1, "mae_depth_m": figures["mae_depth_m"]}
                    save_checkpoint(out_dir / "best.pt", average.model, None, step + 1, cfg, {**info, "val": figures})
        if (step + 1) % tcfg.checkpoint_every == 0:
            save_resume_point(step + 1)
    save_resume_point(tcfg.steps)
    if rank == 0:
        if best["step"] is not None:
            shutil.copyfile(out_dir / "best.pt", out_dir / "model.pt")
        else:
            save_checkpoint(out_dir / "model.pt", average.model, None, tcfg.steps, cfg, info)
        log.close()
    if world > 1:
        digests = [None] * world
        dist.all_gather_object(digests, weights_digest(net))
        if rank == 0:
            with open(out_dir / "log.jsonl", "a") as f:
                f.write(json.dumps({"event": "ddp_weight_check", "sha256_per_rank": digests}) + "\n")
        # The DDP reducer holds gloo work objects; freed after destroy, they can abort the interpreter at exit.
        del model
        gc.collect()
        dist.barrier()
        dist.destroy_process_group()
        if len(set(digests)) != 1:
            raise RuntimeError(f"ranks ended with different weights: {digests}")
    return out_dir / "model.pt"
