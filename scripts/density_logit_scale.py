"""Depth error against a factor on the density logit: a script that prints figures (and can write the checkpoint).

    .venv/bin/python scripts/density_logit_scale.py --model occupancy/models/default/model.pt --data data/val \
        --split all [--scales 1.25 1.5 2] [--write-scale 1.5 --out runs/cal/model.pt] [--threads 2]

`RendererMLP.scale_density_logit(f)` makes sigma = softplus(f * s): alpha >= 0.5 where s >= 0 as before, so the
occupied set (IoU, completeness, Chamfer) stays, while faint alpha in front of surfaces, which makes the depth rule
fire early, gets fainter for f > 1. For each factor, the depth MAE on the dataset's `--split` (left eye at the
L+M+R poses, as training's validation), pooled over the object pixels of all scenes, and the per-scene change
against f = 1: mean, standard deviation, standard error, and in how many scenes it is lower.
"""

from __future__ import annotations

import argparse
import copy

import torch

from occupancy.data import load_dataset
from occupancy.evaluate import pooled, scene_depth_mae, scene_totals
from occupancy.metrics import paired_change
from occupancy.model.network import load_checkpoint
from occupancy.precision import resolve_precision


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="all")
    ap.add_argument("--scales", type=float, nargs="+", default=[0.75, 1.25, 1.5, 1.75, 2.0, 2.5])
    ap.add_argument("--write-scale", type=float, default=None, help="write the model scaled by this factor to --out")
    ap.add_argument("--out", default=None)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if (args.write_scale is None) != (args.out is None):
        ap.error("--write-scale and --out go together")
    torch.set_num_threads(args.threads)
    net, ckpt = load_checkpoint(args.model)
    scenes = load_dataset(args.data, args.split)
    precision = resolve_precision("auto", torch.device("cpu"))
    base = scene_totals(net, scenes, precision)
    base_mae = scene_depth_mae(base)
    pooled_mm = pooled(base).mean("mae_depth_m") * 1000
    print(f"{len(scenes)} scenes of {args.data} ({args.split}); scale 1: depth MAE {pooled_mm:.2f} mm")
    for factor in args.scales:
        scaled = copy.deepcopy(net)
        scaled.field.mlp.scale_density_logit(factor)
        per_scene = scene_totals(scaled, scenes, precision)
        change = paired_change(base_mae, scene_depth_mae(per_scene))
        print(
            f"scale {factor:5.3f}: depth MAE {pooled(per_scene).mean('mae_depth_m') * 1000:6.2f} mm; per scene "
            f"against scale 1: {change}"
        )
    if args.out:
        net.field.mlp.scale_density_logit(args.write_scale)
        torch.save({**ckpt, "model": net.state_dict(), "density_logit_scale": args.write_scale}, args.out)
        print(args.out)


if __name__ == "__main__":
    main()
