"""Depth error of several models on the same scenes, paired per scene: a script that prints figures.

    .venv/bin/python scripts/compare_models.py --models models/default/model.pt runs/seed5/model.pt \
        --data data/val [--split all] [--setting left_lmr] [--threads 2]

For each model, the depth MAE on the dataset's `--split` under one source `--setting` (left eye at the L+M+R poses
by default, as training's validation), pooled over the object pixels of all scenes, and for every model after the
first its per-scene change against the first: mean, standard deviation, standard error, and in how many scenes it
is lower. The standard error says how far a difference between two models stands out from the scene-to-scene
noise of the set; the pooled MAE is the figure training's validation and `occupancy eval` report.
"""

from __future__ import annotations

import argparse

import torch

from occupancy.data import EVAL_SOURCE_SETTINGS, load_dataset
from occupancy.evaluate import pooled, scene_depth_mae, scene_totals
from occupancy.metrics import paired_change
from occupancy.model.network import load_checkpoint
from occupancy.precision import resolve_precision


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", required=True, help="checkpoints; the first is the base of the pairs")
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="all")
    ap.add_argument("--setting", default="left_lmr", choices=sorted(EVAL_SOURCE_SETTINGS))
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    scenes = load_dataset(args.data, args.split)
    precision = resolve_precision("auto", torch.device("cpu"))
    print(f"{len(scenes)} scenes of {args.data} ({args.split}), setting {args.setting}, renderer MLP in {precision}")
    base_mae = None
    for path in args.models:
        net, ckpt = load_checkpoint(path)
        per_scene = scene_totals(net, scenes, precision, args.setting)
        line = (
            f"{path} (step {ckpt.get('step', '?')}): depth MAE {pooled(per_scene).mean('mae_depth_m') * 1000:6.2f} mm"
        )
        if base_mae is None:
            base_mae = scene_depth_mae(per_scene)
        else:
            line += f"; per scene against {args.models[0]}: {paired_change(base_mae, scene_depth_mae(per_scene))}"
        print(line, flush=True)


if __name__ == "__main__":
    main()
