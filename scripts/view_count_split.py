"""Depth error of two source settings on the same pixels, split by how many views of each setting see them: a
script that prints figures.

    .venv/bin/python scripts/view_count_split.py --model occupancy/models/default/model.pt --data data/sim \
        --split eval [--settings stereo_mid left_lmr] [--threads 2] [--precision auto]

For every object pixel of the paper's 4 target viewpoints (as `occupancy eval` scores them), each setting's view
count: how many of its source views see the pixel's surface point (inside the image and not behind that view's
sensor depth + 1 cm, the rule of `occupancy eval`'s occluded pixels). Both settings are scored on the same pixels,
so each line compares them where the geometry gives them the same or a different number of views. A line per pair
of counts: its share of the object pixels and, pooled over those pixels, each setting's depth MAE (D rule at the
model's sample spacing, no-hit pixels at the workspace exit). The last line is all object pixels, the pooled
figure of `occupancy eval`.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
import torch

from occupancy import metrics
from occupancy.data import EVAL_SOURCE_SETTINGS, load_dataset, setting_cameras
from occupancy.evaluate import (
    METRIC_VOXEL_SIZE,
    OCCLUSION_TOL_M,
    ModelPredictor,
    marched_depth,
    target_cameras,
)
from occupancy.model.network import load_checkpoint
from occupancy.precision import PRECISIONS, resolve_precision
from occupancy.render import AlphaGridMarch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="eval")
    ap.add_argument("--settings", nargs=2, default=["stereo_mid", "left_lmr"], choices=sorted(EVAL_SOURCE_SETTINGS))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--precision", choices=PRECISIONS, default="auto", help="of the renderer MLP")
    args = ap.parse_args()
    if args.settings[0] == args.settings[1]:
        ap.error(f"--settings: two different settings, got {args.settings[0]} twice")
    torch.set_num_threads(args.threads)
    net, _ = load_checkpoint(args.model)
    net.eval()
    scenes = load_dataset(args.data, args.split)
    metric_grid = scenes[0].grid.sub_grid(voxel_size=METRIC_VOXEL_SIZE)
    precision = resolve_precision(args.precision, torch.device("cpu"))
    predictor = ModelPredictor(net, precision)
    a, b = args.settings
    pixels = 0
    cells = defaultdict(lambda: np.zeros(3))  # (count a, count b) -> [pixels, |error| sum a, |error| sum b] (m)
    for scene in scenes:
        targets = {name: scene.camera(name) for name in target_cameras(scene)}
        points, sensors, errors, counts = {}, {}, defaultdict(list), defaultdict(list)
        for name, cam in targets.items():
            sensors[name] = scene.depth(name)
            masks = metrics.sensor_masks(cam, sensors[name], metric_grid)
            points[name] = (masks["object"], masks["points"][masks["object"]])
        for setting in args.settings:
            sources = setting_cameras(scene, setting)
            pred = predictor.predict(scene, sources, metric_grid)
            march = AlphaGridMarch(pred.alpha, pred.grid, net.config.sample_spacing)
            src = [(scene.camera(n), scene.depth(n)) for n in sources]
            for name, cam in targets.items():
                obj, obj_points = points[name]
                pred_depth, exit_depth = marched_depth(march, pred, cam)
                filled = metrics.depth_with_no_hit_rule(pred_depth, exit_depth)
                errors[setting].append(np.abs(filled - sensors[name])[obj])
                counts[setting].append(metrics.source_view_count(obj_points, src, OCCLUSION_TOL_M))
        err_a, err_b = np.concatenate(errors[a]), np.concatenate(errors[b])
        count_a, count_b = np.concatenate(counts[a]), np.concatenate(counts[b])
        pixels += len(err_a)
        for key in set(zip(count_a.tolist(), count_b.tolist(), strict=True)):
            sel = (count_a == key[0]) & (count_b == key[1])
            cells[key] += [sel.sum(), err_a[sel].sum(), err_b[sel].sum()]
        print(f"{scene.root.name}: {len(err_a)} object pixels", flush=True)
    print(
        f"\n{len(scenes)} scenes of {args.data} ({args.split}), {args.model}, renderer MLP in {precision}, "
        f"sample spacing {net.config.sample_spacing * 1000:g} mm; {pixels} object pixels"
    )
    print(f"| views of {a} | views of {b} | share of pixels | {a} MAE (mm) | {b} MAE (mm) | {b} - {a} (mm) |")
    print("|---|---|---|---|---|---|")
    rows = [(str(ka), str(kb), cell) for (ka, kb), cell in sorted(cells.items())]
    rows.append(("all", "all", np.sum(list(cells.values()), axis=0)))
    for ka, kb, (n, sum_a, sum_b) in rows:
        mae_a, mae_b = 1000 * sum_a / n, 1000 * sum_b / n
        print(f"| {ka} | {kb} | {100 * n / pixels:.1f} % | {mae_a:.2f} | {mae_b:.2f} | {mae_b - mae_a:+.2f} |")


if __name__ == "__main__":
    main()
