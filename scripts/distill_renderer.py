"""Experiment (not a unit test, not shipped): can a narrower renderer MLP stand in for the shipped one's density?

Distils the shipped model's density head (its logit s, alpha = 1 - exp(-softplus(s))) into a trunk of the same
depth and `--width` channels, on the MLP inputs (volume features, source colour statistics, position) of points
of training scenes: every seen 2 cm voxel centre, the 1 cm voxel centres near surfaces jittered by up to half a
voxel, and random points. It then prints, on eval scenes and against the shipped MLP: the occupied IoU and the
alpha difference on the seen 1 cm voxels, the mean depth difference of the per-sample D rule at 5 mm along the
rays of the mid-pose head RGB-D camera at a quarter of its resolution, and the time per point of both MLPs in fp32
(fused linear + ReLU kernels, as `FrozenField`), on the same threads in one run.

    .venv/bin/python scripts/distill_renderer.py --data data/sim --width 64 --steps 3000
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from occupancy.data import head_pose_index, load_dataset, setting_cameras
from occupancy.engine import OccupancyEngine, SourceView
from occupancy.model.renderer import linear_relu
from occupancy.render import depth_rule, sample_rays

LOGIT_RANGE = 6.0  # beyond +-6 only the side matters: alpha < 0.0025 or > 0.9975


def mlp_inputs(engine: OccupancyEngine, scene, points_world: torch.Tensor) -> torch.Tensor:
    """The MLP's inputs (N, C + 3) at world points (N, 3): point features then the normalised position."""
    field = engine.field
    pos = field.normalized_position(points_world)
    return torch.cat([field.point_features(scene.volume, pos, points_world, scene.views), pos], dim=-1)


def teacher_logit(engine: OccupancyEngine, x: torch.Tensor) -> torch.Tensor:
    mlp = engine.field.mlp
    return mlp.sigma(mlp.trunk(x)).squeeze(-1)


class Student(nn.Module):
    def __init__(self, in_channels: int, width: int, layers: int = 5):
        super().__init__()
        dims = [in_channels] + [width] * layers
        self.trunk = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:], strict=True))
        self.sigma = nn.Linear(width, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.trunk:
            x = F.relu(layer(x))
        return self.sigma(x).squeeze(-1)

    @torch.inference_mode()
    def fused(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.trunk:
            x = linear_relu(x, layer.weight, layer.bias)
        return F.linear(x, self.sigma.weight, self.sigma.bias).squeeze(-1)


def sample_points(engine: OccupancyEngine, scene, rng: np.random.Generator) -> torch.Tensor:
    """World points (N, 3) of one encoded scene: seen 2 cm centres, jittered 1 cm centres near surfaces, random."""
    alpha, seen, grid = engine.workspace_alpha(scene, 0.01)
    _, seen2, grid2 = engine.workspace_alpha(scene, 0.02)
    near = (alpha > 0.01) & (alpha < 0.99) & (seen > 0)
    centres = grid.index_to_world(near.nonzero().numpy())
    jittered = np.concatenate([centres + rng.uniform(-0.005, 0.005, centres.shape) for _ in range(3)])
    coarse = grid2.index_to_world((seen2 > 0).nonzero().numpy())
    lo, hi = np.asarray(engine.workspace.bounds_min), np.asarray(engine.workspace.bounds_max)
    uniform = rng.uniform(lo, hi, (20_000, 3))
    return torch.from_numpy(np.concatenate([coarse, jittered, uniform])).float()


def encoded_scenes(engine: OccupancyEngine, scenes, settings):
    for scene in scenes:
        for setting in settings:
            names = setting_cameras(scene, setting)
            yield scene, engine.encode([SourceView(scene.rgb(n), scene.camera(n)) for n in names])


def per_point_us(fn, x: torch.Tensor, runs: int = 5) -> float:
    fn(x)
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn(x)
        times.append(time.perf_counter() - t0)
    return 1e6 * float(np.median(times)) / len(x)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/sim")
    ap.add_argument("--train-scenes", type=int, default=12)
    ap.add_argument("--eval-scenes", type=int, default=4)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=8192)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    engine = OccupancyEngine(None, threads=args.threads, precision="fp32")

    xs, ys = [], []
    with torch.inference_mode():
        train = load_dataset(args.data, "train", limit=args.train_scenes)
        for _, encoded in encoded_scenes(engine, train, ("left_lmr", "stereo_mid")):
            x = mlp_inputs(engine, encoded, sample_points(engine, encoded, rng))
            xs.append(x)
            ys.append(teacher_logit(engine, x))
    x_train, y_train = torch.cat(xs), torch.cat(ys).clamp(-LOGIT_RANGE, LOGIT_RANGE)
    print(f"training points: {len(x_train)} from {len(train)} scenes x 2 settings")

    student = Student(x_train.shape[1], args.width)
    opt = torch.optim.Adam(student.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    t0 = time.perf_counter()
    for step in range(args.steps):
        idx = torch.randint(0, len(x_train), (args.batch,))
        pred = student(x_train[idx]).clamp(-LOGIT_RANGE, LOGIT_RANGE)
        loss = F.smooth_l1_loss(pred, y_train[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if (step + 1) % 500 == 0:
            print(f"  step {step + 1}: loss {loss.item():.4f} ({time.perf_counter() - t0:.0f} s)")

    def alpha_of(logit):
        return 1.0 - torch.exp(-F.softplus(logit))

    ious, alpha_diffs, depth_diffs = [], [], []
    with torch.inference_mode():
        evals = load_dataset(args.data, "eval", limit=args.eval_scenes)
        for scene, encoded in encoded_scenes(engine, evals, ("left_lmr",)):
            _, seen, grid = engine.workspace_alpha(encoded, 0.01)
            x = mlp_inputs(engine, encoded, torch.from_numpy(grid.index_to_world((seen > 0).nonzero().numpy())).float())
            a_t, a_s = alpha_of(teacher_logit(engine, x)), alpha_of(student.fused(x))
            occ_t, occ_s = a_t >= 0.5, a_s >= 0.5
            ious.append(float((occ_t & occ_s).sum() / max(int((occ_t | occ_s).sum()), 1)))
            alpha_diffs.append(float((a_t - a_s).abs().mean()))
            cam = scene.camera(scene.find("head_rgbd", head_pose_index(scene, "mid"))[0])
            small = cam.resized(cam.width // 4, cam.height // 4)
            origins, dirs, z_scale = small.rays()
            samples = sample_rays(origins, dirs, engine.workspace, engine.sample_spacing)
            xv = mlp_inputs(engine, encoded, samples.points[samples.valid])
            depth = {}
            for name, logit in (("teacher", teacher_logit(engine, xv)), ("student", student.fused(xv))):
                alpha = torch.zeros(samples.valid.shape)
                alpha[samples.valid] = alpha_of(logit)
                depth[name] = depth_rule(alpha, samples.t)[0].numpy() * z_scale
            both = np.isfinite(depth["teacher"]) & np.isfinite(depth["student"])
            depth_diffs.append(1000 * float(np.abs(depth["teacher"] - depth["student"])[both].mean()))
        probe = x[:16384].contiguous()
        teacher_us = per_point_us(lambda v: engine.frozen.density(v[:, :-3], v[:, -3:]), probe)
        student_us = per_point_us(student.fused, probe)
    print(
        f"width {args.width} against the shipped 128, {args.eval_scenes} eval scenes, left_lmr: occupied IoU "
        f"min {min(ious):.4f} mean {np.mean(ious):.4f}; mean |alpha diff| {np.mean(alpha_diffs):.4f}; depth mean "
        f"|diff| {np.mean(depth_diffs):.2f} mm (per scene {', '.join(f'{d:.2f}' for d in depth_diffs)})"
    )
    print(
        f"MLP time per point, fp32, {args.threads} threads, 16,384 points: shipped {teacher_us:.2f} us, "
        f"width {args.width} {student_us:.2f} us ({teacher_us / student_us:.1f}x)"
    )


if __name__ == "__main__":
    main()
