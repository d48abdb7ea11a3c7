"""`occupancy distill`: a model folder plus a narrower density head (density.pt) distilled from its renderer MLP.

The head (`DensityMLP`) reads the MLP's inputs (volume features, source colour statistics, position) and is fitted
to the MLP's density logit s (alpha = 1 - exp(-softplus(s))), clamped to +-LOGIT_RANGE, on points of training
scenes encoded from several source settings (1 to 8 eye views, the eye pair, the static cameras): every seen 2 cm
voxel centre, the 1 cm centres near surfaces jittered by up to half a voxel, and uniform points. The folder it
writes answers occupancy, depth, visibility and queries with the head; colour still comes from the full MLP.

Deterministic for a given machine and thread count: the same arguments write the same density.pt again, so a
release writes the folder that was evaluated (CONTRIBUTING.md).
"""

from __future__ import annotations

import copy
import json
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
from occupancy.model.renderer import DensityMLP, FrozenField
from occupancy.model_files import DENSITY_HEAD_FILE, file_entry

LOGIT_RANGE = 6.0  # beyond +-6 only the side matters: alpha < 0.0025 or > 0.9975
TRAIN_SETTINGS = ("left_mid", "stereo_mid", "left_lmr", "left_n5", "left_n8", "static_only")
PARITY_SETTINGS = ("left_mid", "left_lmr", "left_n8", "static_only")
UNIFORM_POINTS = 20_000
JITTER_COPIES = 3


@dataclass(frozen=True)
class DistillOptions:
    """How a density head is distilled (all recorded in the manifest)."""

    width: int = 64
    layers: int = 5
    steps: int = 20_000
    batch: int = 8192
    lr: float = 1e-3
    train_scenes: int = 12
    parity_scenes: int = 4
    seed: int = 0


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


def per_point_us(frozen: FrozenField, x: torch.Tensor, runs: int = 5) -> float:
    """Median time per point (microseconds) of `frozen`'s MLP on inputs x (N, C + 3)."""
    frozen.density(x[:, :-3], x[:, -3:])
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        frozen.density(x[:, :-3], x[:, -3:])
        times.append(time.perf_counter() - t0)
    return 1e6 * float(np.median(times)) / len(x)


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


def distill_density(
    model_dir: str | Path,
    data: str | Path,
    out: str | Path,
    opts: DistillOptions = DistillOptions(),
    threads: int = 2,
    version: str | None = None,
    int8_eval_results: str | Path | None = None,
    log=print,
) -> Path:
    """Write `model_dir`'s files and a density head distilled from its renderer MLP into `out` (not `model_dir`);
    returns the manifest path. The head learns on the first `opts.train_scenes` training scenes of `data` and is
    checked on its first `opts.parity_scenes` eval scenes. The folder's served evaluation (the int8 rows) no longer
    describes it and is dropped unless `int8_eval_results` gives the distilled folder's own
    (`occupancy eval --served OUT --onnx-precision int8`)."""
    model_dir, out = Path(model_dir), Path(out)
    if out.resolve() == model_dir.resolve():
        raise ValueError(f"--out {out} is the model folder itself: write the distilled folder elsewhere")
    torch.set_num_threads(threads)
    teacher = OccupancyEngine(model_dir, threads=threads, precision="fp32", density_head=False)
    rng = np.random.default_rng(opts.seed)
    train = load_dataset(data, "train", limit=opts.train_scenes)
    parity = load_dataset(data, "eval", limit=opts.parity_scenes)
    if not train or not parity:
        raise ValueError(f"{data}: needs training and eval scenes (split.json), found {len(train)} and {len(parity)}")
    xs, logits = [], []
    t0 = time.perf_counter()
    with torch.inference_mode():
        for scene in train:
            for setting in TRAIN_SETTINGS:
                encoded = encode_setting(teacher, scene, setting)
                x = mlp_inputs(teacher, encoded, teacher_points(teacher, encoded, rng))
                xs.append(x)
                logits.append(teacher.field.mlp.density_logit(x[:, :-3], x[:, -3:]))
    x, logit = torch.cat(xs), torch.cat(logits)
    log(f"{len(x)} points from {len(train)} scenes x {len(TRAIN_SETTINGS)} settings ({time.perf_counter() - t0:.0f} s)")
    head = fit_head(x, logit, opts, log)

    out.mkdir(parents=True, exist_ok=True)
    manifest = copy.deepcopy(teacher.manifest)  # its files' checksums verified as the teacher loaded them
    manifest["files"] = {name: entry for name, entry in manifest["files"].items() if name != DENSITY_HEAD_FILE}
    for name in manifest["files"]:
        shutil.copyfile(model_dir / name, out / name)
    torch.save({k: v.clone() for k, v in head.state_dict().items()}, out / DENSITY_HEAD_FILE)
    manifest["files"][DENSITY_HEAD_FILE] = file_entry(out / DENSITY_HEAD_FILE)
    spec = {
        "file": DENSITY_HEAD_FILE,
        "width": opts.width,
        "layers": opts.layers,
        "teacher": {"file": "renderer.pt", "sha256": manifest["files"]["renderer.pt"]["sha256"]},
        "options": asdict(opts),
        "data": str(data),
        "train_settings": list(TRAIN_SETTINGS),
        "points": len(x),
        "logit_range": LOGIT_RANGE,
    }
    manifest["density_head"] = spec
    _write_manifest(out, manifest)  # the student engine below loads the folder

    student = OccupancyEngine(out, threads=threads, precision="fp32")
    with torch.inference_mode():
        spec["parity"] = served_parity(teacher, student, parity)
        probe = x[:16384].contiguous()
        spec["mlp_us_per_point"] = {
            "teacher": per_point_us(teacher.frozen, probe),
            "head": per_point_us(student.frozen, probe),
            "threads": threads,
            "precision": "fp32",
        }
    if version:
        manifest["version"] = version
    if manifest.get("int8"):
        if int8_eval_results:
            manifest["int8"]["eval"] = json_safe(json.loads(Path(int8_eval_results).read_text()))
        else:
            manifest["int8"].pop("eval", None)
    _write_manifest(out, manifest)
    p = spec["parity"]
    us = spec["mlp_us_per_point"]
    log(
        f"served parity on {p['scenes']} eval scenes x {len(p['settings'])} settings: occupied IoU min "
        f"{p['occupied_iou_min']:.4f} mean {p['occupied_iou_mean']:.4f}; depth |diff| mean "
        f"{p['depth_abs_diff_mm_mean']:.2f} mm (max {p['depth_abs_diff_mm_max']:.2f}), hit disagreement "
        f"{100 * p['depth_hit_disagreement']:.2f} %; MLP {us['teacher']:.2f} -> {us['head']:.2f} us/point "
        f"({us['teacher'] / us['head']:.1f}x, fp32, {threads} threads)"
    )
    return out / "manifest.json"


def _write_manifest(out: Path, manifest: dict) -> None:
    (out / "manifest.json").write_text(json.dumps(json_safe(manifest), indent=2, allow_nan=False) + "\n")
