"""The served distance field against the ground truth's, on simulated scenes: for each scene the engine encodes the
left eye at three head poses (L+M+R), computes the 1 cm ESDF of the whole workspace (`unknown_as` free, since the
ground truth has no unknown space), and this is compared with the ESDF of the scene's ground-truth occupancy on the
same grid (`occupancy.esdf.signed_distance`): the median absolute difference in voxels over the voxels where either
field is under its cap, and the agreement of collision flags for random spheres.

    python scripts/esdf_vs_ground_truth.py --data data/sim --split eval --limit 5 [--spheres 2000]
"""

from __future__ import annotations

import argparse

import numpy as np

from occupancy.data import load_dataset, setting_cameras
from occupancy.engine import OccupancyEngine, SourceView
from occupancy.esdf import DistanceField, signed_distance
from occupancy.model_files import DEFAULT_MODEL_DIR

MAX_DISTANCE_M = 0.2


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=str(DEFAULT_MODEL_DIR), help="exported model folder")
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="eval")
    ap.add_argument("--limit", type=int, default=5)
    ap.add_argument("--spheres", type=int, default=2000, help="random spheres per scene")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    engine = OccupancyEngine(args.model)
    rng = np.random.default_rng(args.seed)
    medians, agreements = [], []
    for scene in load_dataset(args.data, args.split, limit=args.limit):
        views = [SourceView(scene.rgb(n), scene.camera(n)) for n in setting_cameras(scene, "left_lmr")]
        encoded = engine.encode(views)
        served = engine.esdf(encoded, voxel_size=0.01, max_distance=MAX_DISTANCE_M, unknown_as="free")
        labels, gt_grid = scene.gt_labels()
        assert gt_grid.shape == served.grid.shape, (gt_grid.shape, served.grid.shape)
        gt_distance, _ = signed_distance(labels > 0, 0.01, MAX_DISTANCE_M, gradient=False)
        gt = DistanceField(served.grid, served.grid, gt_distance, None, 0.5, MAX_DISTANCE_M, "free")
        near = (np.abs(served.distance) < MAX_DISTANCE_M) | (np.abs(gt_distance) < MAX_DISTANCE_M)
        median_voxels = float(np.median(np.abs(served.distance - gt_distance)[near]) / 0.01)
        lo, hi = np.asarray(served.grid.bounds_min), np.asarray(served.grid.bounds_max)
        centres = rng.uniform(lo, hi, (args.spheres, 3))
        radii = rng.uniform(0.01, 0.1, args.spheres)
        served_hit = served.at(centres)[0] - radii < 0
        gt_hit = gt.at(centres)[0] - radii < 0
        agreement = float(np.mean(served_hit == gt_hit))
        medians.append(median_voxels)
        agreements.append(agreement)
        print(
            f"{scene.root.name}: median |ESDF served - GT| {median_voxels:.2f} voxels over {int(near.sum())} voxels "
            f"near a surface; {args.spheres} spheres: flags agree {100 * agreement:.1f} % "
            f"(GT colliding {100 * gt_hit.mean():.1f} %)"
        )
    print(
        f"{len(medians)} scenes: median of medians {np.median(medians):.2f} voxels (bar: <= 1), sphere agreement "
        f"{100 * np.mean(agreements):.1f} % (bar: >= 95 %)"
    )


if __name__ == "__main__":
    main()
