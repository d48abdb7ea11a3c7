"""Where a model's depth error changes with the number of source views: a script that prints figures.

    .venv/bin/python scripts/view_count_effect.py --model runs/crop9/model.pt --data data/heldout3 \
        [--settings left_n2 left_n3 left_n8] [--split all] [--threads 2]

For each view-count setting, on every scene of `--data`, the model (fp32, as `occupancy eval` scores it) is scored
at the setting's targets (`evaluate.target_cameras`) and its depth error is split three ways:

1. per target role (static RGB-D cameras, the head RGB-D camera), the depth MAE over object pixels and its part
   where the answer lies more than 2 cm in front of the sensor's surface (too near: something predicted in free
   space) or more than 2 cm behind it (too far: a surface missed);
2. the same MAE with the neural volume built from one setting's views and the renderer's point colours read
   from another's (`volume S1, colours S2`, each later setting against the first): which of the two carries the
   change;
3. the false-positive voxels of the 1 cm grid (predicted occupied, free in the ground truth), counted by how many
   of the setting's source views see the voxel as free space (`metrics.source_view_count` on the sources' sensor
   depth: 0, 1, 2 or more) and by their distance to the nearest occupied voxel (1, 2, 3 cm or more).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from scipy.ndimage import distance_transform_edt

from occupancy import metrics
from occupancy.data import EVAL_VIEW_SETTINGS, load_dataset, setting_cameras
from occupancy.evaluate import METRIC_VOXEL_SIZE, OCCLUSION_TOL_M, field_prediction, marched_depth, target_cameras
from occupancy.model import load_checkpoint
from occupancy.model.network import prepare_views
from occupancy.model.renderer import FrozenField
from occupancy.precision import inference_dtype
from occupancy.render import AlphaGridMarch

ROLES = ("static_rgbd", "head_rgbd")
OFF_SURFACE_M = 0.02


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, help="a checkpoint or model file")
    ap.add_argument("--data", required=True, help="a dataset with 3-D ground truth")
    ap.add_argument("--split", default="all")
    ap.add_argument(
        "--settings", nargs="+", default=["left_n2", "left_n3", "left_n8"], choices=sorted(EVAL_VIEW_SETTINGS)
    )
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if len(set(args.settings)) != len(args.settings) or len(args.settings) < 2:
        ap.error("--settings: two or more settings, each once")
    torch.set_num_threads(args.threads)
    net, _ = load_checkpoint(args.model)
    cfg = net.config
    scenes = load_dataset(args.data, args.split)
    if not all(scene.has_ground_truth for scene in scenes):
        ap.error(f"--data: {args.data} has scenes without 3-D ground truth")
    metric_grid = scenes[0].grid.sub_grid(voxel_size=METRIC_VOXEL_SIZE)
    centers = metric_grid.centers()
    frozen = FrozenField(net.field, inference_dtype("fp32"))
    first = args.settings[0]
    pairs = [(s, s) for s in args.settings] + [p for s in args.settings[1:] for p in ((s, first), (first, s))]
    depth = {pair: {(role, part): 0.0 for role in ROLES for part in ("all", "near", "far", "pixels")} for pair in pairs}
    false_positives = {s: np.zeros((3, 3), np.int64) for s in args.settings}
    for scene in scenes:
        labels, _ = scene.gt_labels()
        occupied = labels > 0
        cm_to_occupied = distance_transform_edt(~occupied) * METRIC_VOXEL_SIZE * 100
        encoded = {}
        with torch.inference_mode():
            for setting in args.settings:
                names = setting_cameras(scene, setting)
                cams, images = [scene.camera(n) for n in names], [scene.rgb(n) for n in names]
                views = prepare_views(cams, images, cfg.image_width, cfg.image_height, net.grid)
                encoded[setting] = names, views, net.encode_volume(views).float()
        for volume_of, colours_of in pairs:
            names_v, _, volume = encoded[volume_of]
            names_c, views, _ = encoded[colours_of]
            sources = sorted(set(names_v) | set(names_c))
            with torch.inference_mode():
                pred = field_prediction(
                    volume, net.field, frozen, net.grid, cfg.sample_spacing, "fp32", metric_grid, views
                )
            march = AlphaGridMarch(pred.alpha, pred.grid, cfg.sample_spacing)
            sums = depth[volume_of, colours_of]
            for name in target_cameras(scene, sources):
                role, cam, sensor = scene.cameras[name].role, scene.camera(name), scene.depth(name)
                obj = metrics.sensor_masks(cam, sensor, metric_grid)["object"]
                hit, exit_depth = marched_depth(march, pred, cam)
                error = (metrics.depth_with_no_hit_rule(hit, exit_depth) - sensor)[obj]
                sums[role, "all"] += float(np.abs(error).sum())
                sums[role, "near"] += float(-error[error < -OFF_SURFACE_M].sum())
                sums[role, "far"] += float(error[error > OFF_SURFACE_M].sum())
                sums[role, "pixels"] += float(obj.sum())
            if volume_of == colours_of:
                wrong = np.flatnonzero((pred.occupied & ~occupied).reshape(-1))
                seen = metrics.source_view_count(
                    centers[wrong], [(scene.camera(n), scene.depth(n)) for n in names_v], OCCLUSION_TOL_M
                )
                cm = np.ceil(cm_to_occupied.reshape(-1)[wrong] - 1e-6).astype(int)
                np.add.at(false_positives[volume_of], (np.minimum(seen, 2), np.clip(cm - 1, 0, 2)), 1)
    print(f"{args.model} on {len(scenes)} scenes of {args.data} ({args.split}); depth MAE over object pixels, mm")
    for volume_of, colours_of in pairs:
        sums = depth[volume_of, colours_of]
        label = volume_of if volume_of == colours_of else f"volume {volume_of}, colours {colours_of}"
        parts = []
        for role in ROLES:
            n = max(sums[role, "pixels"], 1.0)
            parts.append(
                f"{role} {sums[role, 'all'] / n * 1000:6.2f} (too near {sums[role, 'near'] / n * 1000:5.2f}, "
                f"too far {sums[role, 'far'] / n * 1000:5.2f})"
            )
        print(f"  {label:36s} " + "; ".join(parts))
    print("false-positive voxels (1 cm), by the source views that see them free (rows) and cm to the nearest occupied:")
    print(f"  {'setting':10s} {'seen by':>8s} {'1 cm':>7s} {'2 cm':>7s} {'>= 3 cm':>8s}")
    for setting, counts in false_positives.items():
        for row, seen_by in enumerate(("0", "1", ">= 2")):
            print(
                f"  {setting:10s} {seen_by:>8s} "
                + " ".join(f"{c:7d}" for c in counts[row, :2])
                + f" {counts[row, 2]:8d}"
            )


if __name__ == "__main__":
    main()
