"""Depth error of several models on the same scenes, paired per scene: a script that prints figures.

    .venv/bin/python scripts/compare_models.py --models occupancy/models/default/model.pt runs/seed5/model.pt \
        --data data/val [--split all] [--setting left_lmr] [--threads 2] [--precision auto]

`--data` may instead name one dataset per model, each holding the same scene layouts (e.g. the same seed rendered
on two rigs: `--models runs/m041/models/default/model.pt occupancy/models/default/model.pt --data data/sim_0.4.1
data/sim --split eval`, 0.4.1 on its rig against the shipped model); the scenes are paired by folder name.

For each model, the depth MAE on the dataset's `--split` under one source `--setting` (left eye at the L+M+R poses
by default, as training's validation), pooled over the object pixels of all scenes, and for every model after the
first its per-scene change against the first: mean, standard deviation, standard error, and in how many scenes it
is lower. The standard error says how far a difference between two models stands out from the scene-to-scene
noise of the set; the pooled MAE is the figure training's validation and `occupancy eval` report.

`--setting` may name several settings (`--setting left_lmr stereo_mid left_mid`, or the view counts `--setting left_n2
left_n3`): the models are compared under each in turn, and then, per model, every later setting against the first,
paired per scene: whether the order of the settings stands out from the noise.
"""

from __future__ import annotations

import argparse

import torch

from occupancy.data import EVAL_SOURCE_SETTINGS, EVAL_VIEW_SETTINGS, load_dataset
from occupancy.evaluate import pooled, scene_depth_mae, scene_totals
from occupancy.metrics import paired_change
from occupancy.model.network import load_checkpoint
from occupancy.precision import PRECISIONS, resolve_precision


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", required=True, help="checkpoints; the first is the base of the pairs")
    ap.add_argument("--data", nargs="+", required=True, help="one dataset, or one per model (paired by scene name)")
    ap.add_argument("--split", default="all")
    ap.add_argument(
        "--setting", nargs="+", default=["left_lmr"], choices=sorted({**EVAL_SOURCE_SETTINGS, **EVAL_VIEW_SETTINGS})
    )
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--precision", choices=PRECISIONS, default="auto", help="of the renderer MLP")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if len(args.data) not in (1, len(args.models)):
        ap.error(f"--data: give one dataset or one per model ({len(args.models)}), got {len(args.data)}")
    datasets = [load_dataset(d, args.split) for d in args.data]
    names = [[scene.root.name for scene in scenes] for scenes in datasets]
    if any(n != names[0] for n in names):
        ap.error("--data: the datasets do not hold the same scenes, so they cannot be paired")
    if len(set(args.setting)) != len(args.setting):
        ap.error(f"--setting: each setting once, got {' '.join(args.setting)}")
    precision = resolve_precision(args.precision, torch.device("cpu"))
    checkpoints = [load_checkpoint(path) for path in args.models]
    labels = [f"{path} on {args.data[i]}" if len(args.data) > 1 else path for i, path in enumerate(args.models)]
    scene_mae = {}  # (model index, setting) -> (scenes,) depth MAE in m
    for setting in args.setting:
        print(
            f"{len(names[0])} scenes of {' / '.join(args.data)} ({args.split}), setting {setting}, "
            f"renderer MLP in {precision}"
        )
        for i, (net, ckpt) in enumerate(checkpoints):
            per_scene = scene_totals(net, datasets[i % len(datasets)], precision, setting)
            scene_mae[i, setting] = scene_depth_mae(per_scene)
            line = (
                f"{labels[i]} (step {ckpt.get('step', '?')}): depth MAE "
                f"{pooled(per_scene).mean('mae_depth_m') * 1000:6.2f} mm"
            )
            if i > 0:
                change = paired_change(scene_mae[0, setting], scene_mae[i, setting])
                line += f"; per scene against {args.models[0]}: {change}"
            print(line, flush=True)
    first = args.setting[0]
    for i, label in enumerate(labels):
        for setting in args.setting[1:]:
            change = paired_change(scene_mae[i, first], scene_mae[i, setting])
            print(f"{label}: {setting} per scene against {first}: {change}", flush=True)


if __name__ == "__main__":
    main()
