"""`occupancy distill`: a model folder plus a narrower density head (density.pt) distilled from its renderer MLP
and, with `--encoder`, the folder's network with a lighter encoder distilled from its own.

The student network (a `LightEncoder` in place of the trained encoder; model.pt's cost volume, U-Net and renderer)
learns in two phases: the teacher's features image by image (every camera of the training scenes, scene and
empty-scene images), then the neural volume those features give through the teacher's frozen U-Net, on whole
source sets (the TRAIN_SETTINGS and random sets of 1 to 8 of a scene's cameras). The volume is what the renderer
reads, so the second phase spends the student's capacity where the answers depend on it. The new folder is a model
of its own: model.pt of the student network, exported as `occupancy export` exports (its int8 U-Net calibrated on
the first dataset, where the teacher has one), with the distillation in the manifest's `distilled_encoder`.

The head (`DensityMLP`) reads the MLP's inputs (volume features, source colour statistics, position) and is fitted
to the MLP's density logit s (alpha = 1 - exp(-softplus(s))), clamped to +-LOGIT_RANGE, on points of training
scenes encoded from several source settings (1 to 8 eye views, the eye pair, the static cameras): every seen 2 cm
voxel centre, the 1 cm centres near surfaces jittered by up to half a voxel, and uniform points. The folder it
writes answers occupancy, depth, visibility and queries with the head; colour still comes from the full MLP.

The head is fitted on volumes of the new folder's own network. Deterministic for a given machine and thread count:
the same arguments write the same weights again, so a release writes the folder that was evaluated
(CONTRIBUTING.md).
"""

from __future__ import annotations

import copy
import json
import math
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from occupancy.data import head_pose_index, load_dataset, setting_cameras, setting_source_cameras
from occupancy.engine import EncodedScene, OccupancyEngine, SourceView
from occupancy.evaluate import json_safe
from occupancy.grid import WorkspaceGrid
from occupancy.model import load_checkpoint
from occupancy.model.network import OccupancyNet, SourceViews, prepare_views, read_checkpoint
from occupancy.model.renderer import DensityMLP, FrozenField
from occupancy.model_files import DENSITY_HEAD_FILE, accuracy_summary, file_entry, load_manifest
from occupancy_export.onnx_export import CHECKPOINT_FILE, export_model

LOGIT_RANGE = 6.0  # beyond +-6 only the side matters: alpha < 0.0025 or > 0.9975
TRAIN_SETTINGS = ("left_mid", "stereo_mid", "left_lmr", "left_n5", "left_n8", "static_only")
PARITY_SETTINGS = ("left_mid", "left_lmr", "left_n8", "static_only")
UNIFORM_POINTS = 20_000
JITTER_COPIES = 3


@dataclass(frozen=True)
class DistillOptions:
    """How a density head, and with `encoder` an encoder, are distilled (all recorded in the manifest)."""

    width: int = 48
    layers: int = 4
    steps: int = 20_000
    batch: int = 8192
    lr: float = 1e-3
    train_scenes: int = 12
    parity_scenes: int = 4
    seed: int = 0
    encoder: bool = False
    encoder_channels: tuple[int, ...] = (24, 32, 64, 64, 64, 64)
    encoder_strides: tuple[int, ...] = (2, 2, 1, 1, 1, 1)
    encoder_feature_steps: int = 3000
    encoder_volume_steps: int = 3000
    encoder_batch: int = 8
    encoder_scenes: int = 40
    encoder_volume_scenes: int = 20
    encoder_feature_lr: float = 2e-3
    encoder_volume_lr: float = 5e-4


def mlp_inputs(engine: OccupancyEngine, scene: EncodedScene, points_world: torch.Tensor) -> torch.Tensor:
    """The MLP's inputs (N, C + 3) at world points (N, 3): point features, then the normalised position."""
    field = engine.field
    pos = field.normalized_position(points_world)
    return torch.cat([field.point_features(scene.volume, pos, points_world, scene.views), pos], dim=-1)


def teacher_points(engine: OccupancyEngine, scene: EncodedScene, rng: np.random.Generator) -> torch.Tensor:
    """World points (N, 3) of one encoded scene: seen 2 cm centres, jittered 1 cm centres near surfaces, uniform."""
    alpha, seen, grid = engine.workspace_alpha(scene, 0.01)
    _, seen_coarse, grid_coarse = engine.workspace_alpha(scene, 0.02)
    near = (alpha > 0.01) & (alpha < 0.99) & (seen > 0)
    centres = grid.index_to_world(near.nonzero().numpy())
    half = grid.voxel_size / 2
    jittered = [centres + rng.uniform(-half, half, centres.shape) for _ in range(JITTER_COPIES)]
    coarse = grid_coarse.index_to_world((seen_coarse > 0).nonzero().numpy())
    lo, hi = np.asarray(engine.workspace.bounds_min), np.asarray(engine.workspace.bounds_max)
    uniform = rng.uniform(lo, hi, (UNIFORM_POINTS, 3))
    return torch.from_numpy(np.concatenate([coarse, *jittered, uniform])).float()


def encode_setting(engine: OccupancyEngine, scene, setting: str) -> EncodedScene:
    names, cameras = setting_cameras(scene, setting), setting_source_cameras(scene, setting)
    return engine.encode([SourceView(scene.rgb(n), c) for n, c in zip(names, cameras, strict=True)])


def fit_head(x: torch.Tensor, logit: torch.Tensor, opts: DistillOptions, log=print) -> DensityMLP:
    """A DensityMLP fitted to `logit` (N,) at inputs `x` (N, C + 3): Adam, cosine schedule, smooth L1 on logits
    clamped to +-LOGIT_RANGE."""
    torch.manual_seed(opts.seed)
    gen = torch.Generator().manual_seed(opts.seed)
    head = DensityMLP(x.shape[1], opts.width, opts.layers)
    target = logit.clamp(-LOGIT_RANGE, LOGIT_RANGE)
    opt = torch.optim.Adam(head.parameters(), lr=opts.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, opts.steps)
    t0 = time.perf_counter()
    for step in range(opts.steps):
        idx = torch.randint(0, len(x), (opts.batch,), generator=gen)
        pred = head.density_logit(x[idx, :-3], x[idx, -3:]).clamp(-LOGIT_RANGE, LOGIT_RANGE)
        loss = F.smooth_l1_loss(pred, target[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if (step + 1) % 2000 == 0 or step + 1 == opts.steps:
            log(f"  step {step + 1}/{opts.steps}: loss {loss.item():.4f} ({time.perf_counter() - t0:.0f} s)")
    return head.eval()


def _median_s(fn, runs: int) -> float:
    """Median seconds of `runs` calls of fn(), after one call to warm up."""
    fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def per_point_us(frozen: FrozenField, x: torch.Tensor, runs: int = 5) -> float:
    """Median time per point (microseconds) of `frozen`'s MLP on inputs x (N, C + 3)."""
    return 1e6 * _median_s(lambda: frozen.density(x[:, :-3], x[:, -3:]), runs) / len(x)


def served_parity(teacher: OccupancyEngine, student: OccupancyEngine, scenes, settings=PARITY_SETTINGS) -> dict:
    """The served answers of both engines on the same requests: occupied IoU of the 1 cm workspace grid (alpha >=
    0.5), and depth at the mid-pose head RGB-D camera (fast path): mean |difference| where both hit, and the share
    of pixels where one hits and the other not."""
    ious, depth_mm, disagree = [], [], []
    for scene in scenes:
        camera = scene.camera(scene.find("head_rgbd", head_pose_index(scene, "mid"))[0])
        for setting in settings:
            a, b = encode_setting(teacher, scene, setting), encode_setting(student, scene, setting)
            occ_a = teacher.workspace_alpha(a, 0.01)[0] >= 0.5
            occ_b = student.workspace_alpha(b, 0.01)[0] >= 0.5
            ious.append(float((occ_a & occ_b).sum()) / max(int((occ_a | occ_b).sum()), 1))
            d_a, d_b = teacher.depth(a, camera).depth_m, student.depth(b, camera).depth_m
            hit_a, hit_b = np.isfinite(d_a), np.isfinite(d_b)
            both = hit_a & hit_b
            depth_mm.append(1000 * float(np.abs(d_a - d_b)[both].mean()) if both.any() else 0.0)
            disagree.append(float((hit_a != hit_b).mean()))
    return {
        "scenes": len(scenes),
        "settings": list(settings),
        "occupied_iou_min": min(ious),
        "occupied_iou_mean": float(np.mean(ious)),
        "depth_abs_diff_mm_mean": float(np.mean(depth_mm)),
        "depth_abs_diff_mm_max": max(depth_mm),
        "depth_hit_disagreement": float(np.mean(disagree)),
    }


EMPTY_IMAGE_EVERY = 4  # every 4th camera of a scene also gives its empty-scene image to the feature phase
RANDOM_SUBSETS = 6  # per scene in the volume phase, besides TRAIN_SETTINGS: random sets of any of its cameras
RANDOM_SUBSET_VIEWS = (1, 2, 3, 3, 4, 5, 8)  # their sizes, drawn uniformly from this list
LR_FLOOR = 0.05  # the encoder's cosine schedules end at this share of their initial rate
VOLUME_FEATURE_WEIGHT = 0.1  # volume phase loss: volume error + this x feature error (each per-channel normalised)
# the volume error weighs SURFACE_WEIGHT times more within one voxel of a voxel where the teacher's alpha exceeds
# SURFACE_ALPHA: there the answers (the 0.5 crossing, the occupied voxels) move with the volume
SURFACE_WEIGHT = 5.0
SURFACE_ALPHA = 0.02


@dataclass
class VolumeSample:
    """One source set of the encoder's volume and joint phases: images (V, 3, H, W) uint8 at the model size, their
    projection (V, 3, 4) and image_size (V, 2) (`SourceViews`), the teacher's features (V, C, H/4, W/4) and neural
    volume (1, C', nx, ny, nz) on them, float16, and the volume error's weight (1, 1, nx, ny, nz) (SURFACE_WEIGHT)."""

    images: torch.Tensor
    projection: torch.Tensor
    image_size: torch.Tensor
    features: torch.Tensor
    volume: torch.Tensor
    weight: torch.Tensor

    def views(self) -> SourceViews:
        return SourceViews(self.images.float() / 255.0, self.projection, self.image_size, [])


def _normalise(engine: OccupancyEngine, images_u8: torch.Tensor) -> torch.Tensor:
    """images (V, 3, H, W) uint8 -> the encoder's input, normalised as the engine normalises."""
    return (images_u8.float() / 255.0 - torch.from_numpy(engine.mean)) / torch.from_numpy(engine.std)


def _model_size_views(engine: OccupancyEngine, scene, names: list[str], images: list[np.ndarray]):
    """(images uint8 (V, 3, H, W) at the model size, cropped as the engine crops them, their SourceViews) of
    `names`' images of `scene`."""
    cameras = [scene.camera(n) for n in names]
    views = prepare_views(cameras, images, engine.image_width, engine.image_height, engine.workspace)
    return (views.images * 255).round().to(torch.uint8), views


def teacher_features(engine: OccupancyEngine, images_u8: torch.Tensor) -> torch.Tensor:
    """The engine's encoder.onnx on images (V, 3, H, W) uint8 -> features (V, C, H/4, W/4) float32."""
    return torch.from_numpy(engine.encoder.run(None, {"images": _normalise(engine, images_u8).numpy()})[0])


def feature_set(engine: OccupancyEngine, datasets, opts: DistillOptions) -> tuple[torch.Tensor, torch.Tensor]:
    """The feature phase's images (N, 3, H, W) uint8 and the teacher's features (N, C, H/4, W/4) float16: every
    camera of the first `opts.encoder_scenes` training scenes of each dataset, scene and empty-scene images."""
    images, features = [], []
    for data in datasets:
        for scene in load_dataset(data, "train", limit=opts.encoder_scenes):
            names = list(scene.cameras)
            pairs = [(n, scene.rgb(n)) for n in names] + [(n, scene.empty(n)) for n in names[::EMPTY_IMAGE_EVERY]]
            for s in range(0, len(pairs), 8):
                chunk = pairs[s : s + 8]
                u8, _ = _model_size_views(engine, scene, [n for n, _ in chunk], [im for _, im in chunk])
                images.append(u8)
                features.append(teacher_features(engine, u8).half())
    return torch.cat(images), torch.cat(features)


def volume_set(engine: OccupancyEngine, scenes, rng: np.random.Generator | None) -> list[VolumeSample]:
    """The teacher's features and volumes on source sets of `scenes`: each of TRAIN_SETTINGS, and with `rng`
    RANDOM_SUBSETS random sets of any of a scene's cameras."""
    samples = []
    for scene in scenes:
        names = list(scene.cameras)
        subsets = [setting_cameras(scene, setting) for setting in TRAIN_SETTINGS]
        if rng is not None:
            sizes = rng.choice(RANDOM_SUBSET_VIEWS, RANDOM_SUBSETS)
            subsets += [list(rng.choice(names, min(int(v), len(names)), replace=False)) for v in sizes]
        for subset in subsets:
            u8, views = _model_size_views(engine, scene, subset, [scene.rgb(n) for n in subset])
            features = teacher_features(engine, u8)
            volume = engine.neural_volume(
                features.numpy(), views.images.numpy(), views.projection.numpy(), views.image_size.numpy()
            )
            # the cost volume's grid is the workspace at the native voxel size: the teacher's alpha on it
            encoded = EncodedScene(torch.from_numpy(volume), views)
            alpha = engine.workspace_alpha(encoded, engine.native_voxel_size)[0]
            near = F.max_pool3d((alpha > SURFACE_ALPHA).float()[None, None], 3, stride=1, padding=1)
            samples.append(
                VolumeSample(
                    u8,
                    views.projection,
                    views.image_size,
                    features.half(),
                    torch.from_numpy(volume).half(),
                    1.0 + SURFACE_WEIGHT * near,
                )
            )
    return samples


def _cosine(opt: torch.optim.Optimizer, steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    return torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: LR_FLOOR + (1 - LR_FLOOR) * 0.5 * (1 + math.cos(math.pi * min(s, steps) / max(steps, 1)))
    )


def _channel_scale(x: torch.Tensor) -> torch.Tensor:
    """Per-channel standard deviation (1, C, 1, ...) of x (N, C, ...), the loss's normalisation."""
    dims = [0, *range(2, x.dim())]
    return x.float().std(dim=dims, keepdim=True) + 1e-3


def student_network(net: OccupancyNet, opts: DistillOptions) -> OccupancyNet:
    """`net` with a fresh LightEncoder of `opts`' layers in place of its encoder: the same cost volume, U-Net (a
    copy) and renderer."""
    config = net.config.updated(
        {"encoder_channels": list(opts.encoder_channels), "encoder_strides": list(opts.encoder_strides)},
        "distill options",
    )
    torch.manual_seed(opts.seed)
    student = OccupancyNet(config)
    missing, unexpected = student.load_state_dict(
        {k: v for k, v in net.state_dict().items() if not k.startswith("encoder.")}, strict=False
    )
    if unexpected or any(not k.startswith("encoder.") for k in missing):
        raise ValueError(f"the student network does not take the teacher's weights: {unexpected or missing}")
    return student


def _log_step(log, phase: str, step: int, steps: int, loss: float, t0: float) -> None:
    if (step + 1) % 500 == 0 or step + 1 == steps:
        log(f"  {phase} step {step + 1}/{steps}: loss {loss:.4f} ({time.perf_counter() - t0:.0f} s)")


def fit_encoder_features(
    engine: OccupancyEngine, student: OccupancyNet, images, features, opts: DistillOptions, log=print
) -> None:
    """Phase 1, in place: the student's encoder features against the teacher's on single images (batches of
    opts.encoder_batch), per-channel normalised squared error, Adam with a cosine schedule."""
    gen = torch.Generator().manual_seed(opts.seed)
    scale = _channel_scale(features[:256])
    encoder = student.encoder.train()
    opt = torch.optim.Adam(encoder.parameters(), lr=opts.encoder_feature_lr)
    sched = _cosine(opt, opts.encoder_feature_steps)
    t0 = time.perf_counter()
    for step in range(opts.encoder_feature_steps):
        idx = torch.randint(0, len(images), (opts.encoder_batch,), generator=gen)
        loss = (((encoder(_normalise(engine, images[idx])) - features[idx].float()) / scale) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        _log_step(log, "features", step, opts.encoder_feature_steps, loss.item(), t0)


def _student_volume(student: OccupancyNet, sample: VolumeSample) -> tuple[torch.Tensor, torch.Tensor, SourceViews]:
    """(student features, neural volume, source views) of one sample through the student network."""
    views = sample.views()
    features = student.encoder(student.normalize(views.images))
    volume = student.unet(student.cost_volume(features, views.images, views.projection, views.image_size))
    return features, volume, views


def fit_encoder_volume(student: OccupancyNet, samples, opts: DistillOptions, log=print) -> None:
    """Phase 2, in place: the neural volume of the student's features (through its frozen copy of the teacher's
    U-Net) against the teacher's, weighted towards surfaces (SURFACE_WEIGHT), plus VOLUME_FEATURE_WEIGHT
    x the feature error, one source set per step."""
    student.unet.requires_grad_(False)
    volume_scale = _channel_scale(torch.cat([s.volume for s in samples[:32]]))
    feature_scale = _channel_scale(torch.cat([s.features for s in samples[:32]]))
    order = torch.randint(
        0, len(samples), (opts.encoder_volume_steps,), generator=torch.Generator().manual_seed(opts.seed)
    )
    opt = torch.optim.Adam(student.encoder.parameters(), lr=opts.encoder_volume_lr)
    sched = _cosine(opt, opts.encoder_volume_steps)
    t0 = time.perf_counter()
    for step, i in enumerate(order.tolist()):
        sample = samples[i]
        features, volume, _ = _student_volume(student, sample)
        volume_error = (((volume - sample.volume.float()) / volume_scale) ** 2 * sample.weight).sum(1)
        feature_error = (((features - sample.features.float()) / feature_scale) ** 2).mean()
        loss = volume_error.mean() / sample.weight.mean() / volume.shape[1] + VOLUME_FEATURE_WEIGHT * feature_error
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        _log_step(log, "volume", step, opts.encoder_volume_steps, loss.item(), t0)
    student.unet.requires_grad_(True)


def _density_logit(student: OccupancyNet, volume, points_world, views) -> torch.Tensor:
    field = student.field
    pos = field.normalized_position(points_world)
    return field.mlp.density_logit(field.point_features(volume, pos, points_world, views), pos)


@torch.no_grad()
def student_errors(engine: OccupancyEngine, student: OccupancyNet, samples) -> dict:
    """The student against the teacher on held-out samples: relative squared error, sum (student - teacher)^2 /
    sum teacher^2, of the features and of the volume; and at the 1 cm workspace centres the IoU of their occupied
    voxels (alpha >= 0.5: logit > 0), mean and least, and the mean |logit difference| (clamped to +-LOGIT_RANGE)."""
    f_err = f_ref = v_err = v_ref = 0.0
    ious, logit_diff = [], []
    ws = engine.workspace
    centres = torch.from_numpy(WorkspaceGrid(ws.bounds_min, ws.bounds_max, 0.01).centers()).float()
    for s in samples:
        features, volume, views = _student_volume(student, s)
        f_err += float(((features - s.features.float()) ** 2).sum())
        f_ref += float((s.features.float() ** 2).sum())
        v_err += float(((volume - s.volume.float()) ** 2).sum())
        v_ref += float((s.volume.float() ** 2).sum())
        mine = _density_logit(student, volume, centres, views).clamp(-LOGIT_RANGE, LOGIT_RANGE)
        theirs = _density_logit(student, s.volume.float(), centres, views).clamp(-LOGIT_RANGE, LOGIT_RANGE)
        both, either = int(((mine > 0) & (theirs > 0)).sum()), int(((mine > 0) | (theirs > 0)).sum())
        ious.append(both / max(either, 1))
        logit_diff.append(float((mine - theirs).abs().mean()))
    return {
        "sources": len(samples),
        "feature_rel_sq_error": f_err / f_ref,
        "volume_rel_sq_error": v_err / v_ref,
        "occupied_iou_mean": float(np.mean(ious)),
        "occupied_iou_min": min(ious),
        "logit_abs_diff_mean": float(np.mean(logit_diff)),
    }


def encoder_ms(session, images: np.ndarray, runs: int = 7) -> float:
    """Median ms of an onnxruntime encoder session on normalised images (V, 3, H, W)."""
    return 1000 * _median_s(lambda: session.run(None, {"images": images}), runs)


def distill_network(
    model_dir: Path, datasets, opts: DistillOptions, threads: int, log=print
) -> tuple[OccupancyNet, dict]:
    """The folder's network with a LightEncoder distilled from its encoder (`student_network`), in two phases on
    the training scenes of `datasets` (module docstring), and the manifest's description of the distillation."""
    teacher = OccupancyEngine(model_dir, threads=threads, onnx_precision="fp32", density_head=False)
    net, _ = load_checkpoint(model_dir / CHECKPOINT_FILE)
    student = student_network(net, opts)
    t0 = time.perf_counter()
    images, features = feature_set(teacher, datasets, opts)
    log(f"encoder, features: {len(images)} images ({time.perf_counter() - t0:.0f} s)")
    fit_encoder_features(teacher, student, images, features, opts, log)
    del images, features
    rng = np.random.default_rng(opts.seed)
    scenes = [s for data in datasets for s in load_dataset(data, "train", limit=opts.encoder_volume_scenes)]
    samples = volume_set(teacher, scenes, rng)
    log(f"encoder, volume: {len(samples)} source sets from {len(scenes)} scenes")
    fit_encoder_volume(student, samples, opts, log)
    student.eval()
    source_sets = len(samples)
    del samples
    held_out = volume_set(teacher, load_dataset(datasets[0], "eval", limit=opts.parity_scenes), None)
    spec = {
        "channels": list(opts.encoder_channels),
        "strides": list(opts.encoder_strides),
        "teacher": {
            name: teacher.manifest["files"][name]["sha256"] for name in (CHECKPOINT_FILE, "encoder.onnx", "volume.onnx")
        },
        "data": [str(d) for d in datasets],
        "train_settings": list(TRAIN_SETTINGS),
        "random_subsets_per_scene": RANDOM_SUBSETS,
        "source_sets": source_sets,
        "held_out": {"split": "eval", "scenes": opts.parity_scenes, **student_errors(teacher, student, held_out)},
    }
    return student, spec


def write_student(
    model_dir: Path, teacher_manifest: dict, student: OccupancyNet, out: Path, version: str | None, datasets
) -> dict:
    """Write the student network as a model folder of its own into `out`: model.pt (the teacher checkpoint's
    training record and config with the student's encoder, the student's weights and model config, `distilled_from`
    the teacher's sha256 from its verified `teacher_manifest`), exported as `occupancy export` exports, its int8
    U-Net calibrated on the first dataset where the teacher has one. Returns the new manifest (its `eval` empty
    until `occupancy record-eval --eval`)."""
    ckpt = read_checkpoint(model_dir / CHECKPOINT_FILE)
    if isinstance(ckpt.get("config"), dict) and isinstance(ckpt["config"].get("model"), dict):
        # the training config's model section describes the network the folder holds
        cfg = student.config
        ckpt["config"]["model"].update(
            encoder_channels=list(cfg.encoder_channels), encoder_strides=list(cfg.encoder_strides)
        )
    ckpt.update(
        model={k: v.clone() for k, v in student.state_dict().items()},
        model_config=student.config.to_dict(),
        optimizer=None,
        distilled_from={"file": CHECKPOINT_FILE, "sha256": teacher_manifest["files"][CHECKPOINT_FILE]["sha256"]},
    )
    torch.save(ckpt, out / CHECKPOINT_FILE)
    int8 = teacher_manifest.get("int8")
    export_model(
        out / CHECKPOINT_FILE,
        out,
        version=version or teacher_manifest["version"],
        int8_calibration=datasets[0] if int8 else None,
        calibration_scenes=int(int8.get("calibration", {}).get("scenes", 8)) if int8 else 8,
    )
    return load_manifest(out)


def distill_model(
    model_dir: str | Path,
    data,
    out: str | Path,
    opts: DistillOptions = DistillOptions(),
    threads: int = 2,
    version: str | None = None,
    int8_eval_results: str | Path | None = None,
    log=print,
) -> Path:
    """Write `model_dir`'s files, or with `opts.encoder` a student network's (`distill_network`), and a density
    head distilled from the renderer MLP into `out` (not `model_dir`); returns the manifest path.

    data: one dataset folder or several. The encoder learns on the training scenes of all of them; the head learns
    on the first `opts.train_scenes` training scenes of the first, encoded by the new folder's network, and the new
    folder's served answers are checked against `model_dir`'s on the first `opts.parity_scenes` eval scenes of the
    first. The folder's served evaluations (int8.eval, int8.any_rig_eval) no longer describe it and are dropped
    unless `int8_eval_results` gives the distilled folder's own (`occupancy eval --served OUT --onnx-precision int8`);
    with `opts.encoder` the checkpoint's evaluation (`eval`) is dropped too (`occupancy record-eval --eval`)."""
    model_dir, out = Path(model_dir), Path(out)
    datasets = [Path(d) for d in ([data] if isinstance(data, str | Path) else data)]
    if out.resolve() == model_dir.resolve():
        raise ValueError(f"--out {out} is the model folder itself: write the distilled folder elsewhere")
    if not datasets:
        raise ValueError("--data: give at least one dataset folder")
    int8_eval = _read_results(int8_eval_results) if int8_eval_results else None
    if opts.encoder and not (model_dir / CHECKPOINT_FILE).exists():
        raise ValueError(f"{model_dir / CHECKPOINT_FILE}: missing; distilling an encoder needs the training checkpoint")
    torch.set_num_threads(threads)
    teacher = OccupancyEngine(model_dir, threads=threads, precision="fp32", density_head=False)
    if opts.encoder and CHECKPOINT_FILE not in teacher.manifest["files"]:
        raise ValueError(f"{model_dir / 'manifest.json'}: lists no sha256 for {CHECKPOINT_FILE}, the teacher network")
    train = load_dataset(datasets[0], "train", limit=opts.train_scenes)
    parity = load_dataset(datasets[0], "eval", limit=opts.parity_scenes)
    if not train or not parity:
        raise ValueError(
            f"{datasets[0]}: needs training and eval scenes (split.json), found {len(train)} and {len(parity)}"
        )

    out.mkdir(parents=True, exist_ok=True)
    (out / DENSITY_HEAD_FILE).unlink(missing_ok=True)
    if opts.encoder:
        student, encoder_spec = distill_network(model_dir, datasets, opts, threads, log)
        manifest = write_student(model_dir, teacher.manifest, student, out, version, datasets)
        manifest["distilled_encoder"] = encoder_spec
    else:
        manifest = copy.deepcopy(teacher.manifest)  # its files' checksums verified as the teacher loaded them
        manifest.pop("density_head", None)
        if manifest.get("int8"):  # the teacher's served figures do not describe the new folder
            manifest["int8"].pop("eval", None)
            manifest["int8"].pop("any_rig_eval", None)
        manifest["files"] = {name: entry for name, entry in manifest["files"].items() if name != DENSITY_HEAD_FILE}
        for name in manifest["files"]:
            shutil.copyfile(model_dir / name, out / name)
    _write_manifest(out, manifest)  # the engine below encodes with the new folder's network
    # the head learns the MLP on the volumes it will serve: those of the new folder's network
    encoding = OccupancyEngine(out, threads=threads, precision="fp32", density_head=False)
    rng = np.random.default_rng(opts.seed)
    xs, logits = [], []
    t0 = time.perf_counter()
    with torch.inference_mode():
        for scene in train:
            for setting in TRAIN_SETTINGS:
                encoded = encode_setting(encoding, scene, setting)
                x = mlp_inputs(encoding, encoded, teacher_points(encoding, encoded, rng))
                xs.append(x)
                logits.append(encoding.field.mlp.density_logit(x[:, :-3], x[:, -3:]))
    x, logit = torch.cat(xs), torch.cat(logits)
    log(f"{len(x)} points from {len(train)} scenes x {len(TRAIN_SETTINGS)} settings ({time.perf_counter() - t0:.0f} s)")
    head = fit_head(x, logit, opts, log)
    torch.save({k: v.clone() for k, v in head.state_dict().items()}, out / DENSITY_HEAD_FILE)
    manifest["files"][DENSITY_HEAD_FILE] = file_entry(out / DENSITY_HEAD_FILE)
    spec = {
        "file": DENSITY_HEAD_FILE,
        "width": opts.width,
        "layers": opts.layers,
        "teacher": {"file": "renderer.pt", "sha256": manifest["files"]["renderer.pt"]["sha256"]},
        "options": asdict(opts),
        "data": str(datasets[0]),
        "train_settings": list(TRAIN_SETTINGS),
        "points": len(x),
        "logit_range": LOGIT_RANGE,
    }
    manifest["density_head"] = spec
    _write_manifest(out, manifest)  # the student engine below loads the folder
    # parity: the new folder's served answers against model_dir's (its network and MLP)
    student_engine = OccupancyEngine(out, threads=threads, precision="fp32")
    with torch.inference_mode():
        spec["parity"] = served_parity(teacher, student_engine, parity)
        probe = x[:16384].contiguous()
        spec["mlp_us_per_point"] = {
            "teacher": per_point_us(teacher.frozen, probe),
            "head": per_point_us(student_engine.frozen, probe),
            "threads": threads,
            "precision": "fp32",
        }
        if opts.encoder:
            names = setting_cameras(parity[0], "left_lmr")
            u8, _ = _model_size_views(student_engine, parity[0], names, [parity[0].rgb(n) for n in names])
            normalised = _normalise(student_engine, u8).numpy()
            manifest["distilled_encoder"]["ms_per_request"] = {
                "views": len(names),
                "teacher": encoder_ms(teacher.encoder, normalised),
                "student": encoder_ms(student_engine.encoder, normalised),
                "threads": threads,
            }
    if version:
        manifest["version"] = version
    if manifest.get("int8") and int8_eval:
        manifest["int8"]["eval"] = json_safe(int8_eval)
    _write_manifest(out, manifest)
    p = spec["parity"]
    us = spec["mlp_us_per_point"]
    log(
        f"served parity with {model_dir} on {p['scenes']} eval scenes x {len(p['settings'])} settings: occupied IoU "
        f"min {p['occupied_iou_min']:.4f} mean {p['occupied_iou_mean']:.4f}; depth |diff| mean "
        f"{p['depth_abs_diff_mm_mean']:.2f} mm (max {p['depth_abs_diff_mm_max']:.2f}), hit disagreement "
        f"{100 * p['depth_hit_disagreement']:.2f} %; MLP {us['teacher']:.2f} -> {us['head']:.2f} us/point "
        f"({us['teacher'] / us['head']:.1f}x, fp32, {threads} threads)"
    )
    return out / "manifest.json"


def _read_results(path: str | Path) -> dict:
    """An eval results.json, or ValueError naming the file."""
    try:
        evaluation = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(evaluation, dict):
        raise ValueError(f"{path}: not an eval results object")
    return evaluation


def _model_rows(results: Path, evaluation: dict) -> list[dict]:
    rows = evaluation.get("rows", [])
    if not isinstance(rows, list) or not all(isinstance(row, dict) for row in rows):
        raise ValueError(f"{results}: 'rows' must be a list of result objects")
    rows = [row for row in rows if row.get("predictor") == "model"]
    if not rows:
        raise ValueError(f"{results}: has no rows of the model (predictor 'model')")
    return rows


def _relative_path_hint(rows: list[dict]) -> str:
    """What to do when a mismatch may come from a relative model_path of `rows`, else ''."""
    if any(not Path(str(row.get("model_path"))).is_absolute() for row in rows):
        return (
            " (a relative model_path is read from the current directory, as eval wrote it: run record-eval where "
            "eval ran)"
        )
    return ""


def _evaluated_paths(rows: list[dict]) -> set[str]:
    return {str(Path(str(row.get("model_path"))).resolve()) for row in rows}  # relative to this directory


def record_eval(
    model_dir: str | Path,
    eval_results: str | Path | None = None,
    int8_eval_results: str | Path | None = None,
    any_rig_eval_results: str | Path | None = None,
) -> Path:
    """Record evaluations in the folder's manifest without writing its weights again; returns the manifest path.

    eval_results: `occupancy eval --model DIR/model.pt`'s results.json, the checkpoint's evaluation with its
    baselines (manifest `eval`, as `occupancy export --eval` records it). int8_eval_results: `occupancy eval
    --served DIR --onnx-precision int8`'s, the folder as served (manifest int8.eval, what the README's figures and
    GET /model report). any_rig_eval_results: the same on the default rig's and rig-family sets' scenes with
    the `views` settings (manifest int8.any_rig_eval; GET /model's `accuracy` reports each). A release evaluates
    the folder where it lies, then records the figures. Refused: results whose model rows evaluate another
    checkpoint or folder (a relative model_path read from the current directory, as eval wrote it), or served ones
    in another precision."""
    model_dir = Path(model_dir)
    if eval_results is None and int8_eval_results is None and any_rig_eval_results is None:
        raise ValueError("give --eval, --int8-eval, --any-rig-eval or several")
    manifest = load_manifest(model_dir)
    if eval_results is not None:
        evaluation = _read_results(eval_results)
        rows = _model_rows(Path(eval_results), evaluation)
        if _evaluated_paths(rows) != {str((model_dir / CHECKPOINT_FILE).resolve())}:
            raise ValueError(
                f"{eval_results}: its model rows evaluate {sorted(_evaluated_paths(rows))}, not "
                f"{model_dir / CHECKPOINT_FILE}{_relative_path_hint(rows)}"
            )
        if any("onnx_precision" in row for row in rows):
            raise ValueError(f"{eval_results}: its model rows are of a served folder, not of the checkpoint")
        manifest["eval"] = json_safe(evaluation)
    for key, results in (("eval", int8_eval_results), ("any_rig_eval", any_rig_eval_results)):
        if results is not None:
            manifest_int8 = manifest.get("int8")
            if not manifest_int8:
                raise ValueError(f"{model_dir}: has no int8 graphs, so no served int8 evaluation to record")
            evaluation = _served_int8_results(model_dir, results)
            if key == "any_rig_eval" and not any(e["rig_family_file"] for e in accuracy_summary({"eval": evaluation})):
                raise ValueError(
                    f"{results}: no dataset of it was drawn from a rig family (its datasets' rig_family_file); "
                    "evaluate the default rig's scenes and a held-out rig set's together"
                )
            manifest_int8[key] = json_safe(evaluation)
    _write_manifest(model_dir, manifest)
    return model_dir / "manifest.json"


def _served_int8_results(model_dir: Path, results: str | Path) -> dict:
    """The eval results.json `results`, refused unless its model rows serve `model_dir` in int8."""
    evaluation = _read_results(results)
    rows = _model_rows(Path(results), evaluation)
    if _evaluated_paths(rows) != {str(model_dir.resolve())}:
        raise ValueError(
            f"{results}: its model rows evaluate {sorted(_evaluated_paths(rows))}, not {model_dir}"
            f"{_relative_path_hint(rows)}"
        )
    precisions = {row.get("onnx_precision") for row in rows}
    if precisions != {"int8"}:
        raise ValueError(f"{results}: its model rows were served in {sorted(map(str, precisions))}, not int8")
    return evaluation


def _write_manifest(out: Path, manifest: dict) -> None:
    (out / "manifest.json").write_text(json.dumps(json_safe(manifest), indent=2, allow_nan=False) + "\n")
