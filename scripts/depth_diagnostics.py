"""Where the depth error comes from, and how good the fused depth labels are: a script that prints figures.

    .venv/bin/python scripts/depth_diagnostics.py --model occupancy/models/default/model.pt --data data/val [--scenes 6]

For the first `--scenes` scenes (all of the dataset's scenes count, as in training's validation):
* hits: the signed error (predicted minus sensor z-depth) of the object pixels where D fires, at the 4 paper
  viewpoints with the left eye at the L+M+R poses as sources, and the share of object pixels without a hit, over
  all viewpoints and per viewpoint (head RGB-D at the mid pose, each static camera);
* labels: `train.fused_depth_labels` against the ground-truth grid at points drawn within 3 cm of the objects: the
  share of points in occupied voxels labelled occupied, and of free points more than 2 cm from any object
  labelled occupied.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from scipy import ndimage

from occupancy import metrics
from occupancy.data import load_dataset, setting_cameras
from occupancy.evaluate import METRIC_VOXEL_SIZE, ModelPredictor, Totals, evaluate_prediction
from occupancy.model.network import load_checkpoint
from occupancy.precision import resolve_precision
from occupancy.train import DepthSensors, fused_depth_labels


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    net, _ = load_checkpoint(args.model)
    net.eval()
    scenes = load_dataset(args.data, "all")[: args.scenes]
    grid = scenes[0].grid.sub_grid(voxel_size=METRIC_VOXEL_SIZE)
    predictor = ModelPredictor(net, resolve_precision("auto", torch.device("cpu")))
    rng = np.random.default_rng(0)
    errors, no_hit, n_object = {}, {}, {}
    for scene in scenes:
        sources = setting_cameras(scene, "left_lmr")
        pred = predictor.predict(scene, sources, grid)
        pred.render_rgb = None
        for name, depth in evaluate_prediction(scene, sources, pred, grid, net.config.sample_spacing, Totals()).items():
            sensor = scene.depth(name)
            obj = metrics.sensor_masks(scene.camera(name), sensor, grid)["object"]
            hit = obj & np.isfinite(depth)
            viewpoint = "head_rgbd" if name.startswith("head_rgbd") else name
            errors.setdefault(viewpoint, []).append((depth - sensor)[hit])
            no_hit[viewpoint] = no_hit.get(viewpoint, 0) + int((obj & ~hit).sum())
            n_object[viewpoint] = n_object.get(viewpoint, 0) + int(obj.sum())

        labels, gt_grid = scene.gt_labels()
        occupied_idx = np.argwhere(labels > 0)
        points = gt_grid.index_to_world(occupied_idx[rng.integers(len(occupied_idx), size=100_000)])
        points = points + rng.uniform(-0.03, 0.03, points.shape)
        points = points[scene.grid.contains(points)]
        free, occupied = fused_depth_labels(torch.from_numpy(points.astype(np.float32)), DepthSensors.from_scene(scene))
        idx, inside = gt_grid.world_to_index(points)
        gt = np.zeros(len(points), bool)
        gt[inside] = labels[tuple(idx[inside].T)] > 0
        far = np.zeros(len(points), bool)
        far[inside] = ndimage.distance_transform_edt(labels == 0)[tuple(idx[inside].T)] * gt_grid.voxel_size > 0.02
        print(
            f"{scene.root.name}: labels occupied in occupied voxels {occupied.numpy()[gt].mean():.3f}, "
            f"free there {free.numpy()[gt].mean():.3f}; occupied at free points > 2 cm from objects "
            f"{occupied.numpy()[far].mean():.4f}"
        )
    for viewpoint in [None, *sorted(errors)]:
        names = sorted(errors) if viewpoint is None else [viewpoint]
        e = 1000 * np.concatenate([x for n in names for x in errors[n]])
        p5, p25, p50, p75, p95 = np.percentile(e, [5, 25, 50, 75, 95])
        missed = sum(no_hit[n] for n in names) / sum(n_object[n] for n in names)
        print(
            f"{viewpoint or 'all viewpoints'}: hits {len(e)} pixels, mean |error| {np.abs(e).mean():.1f} mm, signed "
            f"mean {e.mean():.1f} mm, percentiles 5/25/50/75/95 {p5:.1f} / {p25:.1f} / {p50:.1f} / {p75:.1f} / "
            f"{p95:.1f} mm; object pixels without a hit {missed:.3f}"
        )


if __name__ == "__main__":
    main()
