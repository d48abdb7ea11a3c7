"""Benchmark of the renderer MLP's inference kernels (not a unit test): alpha at N points of the shipped model,
from the neural volume and source views (left eye, L+M+R) of the first eval scene.

Compares, in one run, `NeuralField.alpha` under torch's bf16 autocast and in fp32, each in 131,072-point batches
(what the engine ran before `FrozenField`), against `FrozenField` in bf16 and fp32 (weights cast once, fused
linear + ReLU kernels, 16,384-point batches), and prints the time per call and the largest alpha difference.

    .venv/bin/python scripts/mlp_kernels.py                 # 86,000 points (a depth map's MLP samples), 2 threads
    .venv/bin/python scripts/mlp_kernels.py --points 144000 --threads 1 --data data/sim
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from occupancy.data import load_dataset, setting_cameras
from occupancy.engine import OccupancyEngine, SourceView
from occupancy.model.renderer import FrozenField

OLD_BATCH = 131072


def _median_ms(fn, runs: int) -> float:
    fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - t0))
    return float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=86_000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--data", default="data/sim")
    args = ap.parse_args()
    engine = OccupancyEngine(threads=args.threads)  # the shipped model's renderer, as the engine loads it
    field, grid = engine.field, engine.workspace
    lo, hi = np.asarray(grid.bounds_min), np.asarray(grid.bounds_max)
    gen = torch.Generator().manual_seed(0)
    scene = load_dataset(args.data, "eval", limit=1)[0]
    encoded = engine.encode([SourceView(scene.rgb(n), scene.camera(n)) for n in setting_cameras(scene, "left_lmr")])
    volume, views = encoded.volume, encoded.views
    points = (
        torch.from_numpy(lo).float() + torch.rand(args.points, 3, generator=gen) * torch.from_numpy(hi - lo).float()
    )

    @torch.inference_mode()
    def batched(bf16: bool) -> torch.Tensor:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            return torch.cat(
                [
                    field.alpha(volume, points[s : s + OLD_BATCH], views).float()
                    for s in range(0, len(points), OLD_BATCH)
                ]
            )

    frozen = {dtype: FrozenField(field, dtype) for dtype in (torch.bfloat16, torch.float32)}
    print(f"{args.points} points, {args.threads} threads, median of {args.runs} calls")
    for name, bf16, dtype in (("bf16", True, torch.bfloat16), ("fp32", False, torch.float32)):
        t_old = _median_ms(lambda bf16=bf16: batched(bf16), args.runs)
        t_new = _median_ms(lambda dtype=dtype: frozen[dtype].alpha(volume, points, views), args.runs)
        diff = (frozen[dtype].alpha(volume, points, views) - batched(bf16)).abs().max().item()
        print(
            f"  {name}: NeuralField.alpha{' under autocast' if bf16 else ''} {t_old:7.1f} ms | FrozenField "
            f"{t_new:7.1f} ms | {t_old / t_new:.1f}x faster | max |alpha diff| {diff:.2e}"
        )


if __name__ == "__main__":
    main()
