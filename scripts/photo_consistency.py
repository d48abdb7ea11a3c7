"""How much the source colours at a point say about depth: a script that prints figures (not a test).

For the object pixels of the head RGB-D camera at the mid pose, points are placed along each pixel's ray at
z-depth offsets from the sensor's surface; at each point the RGB of every source view is sampled bilinearly where it
projects (the views that see it in their image; occlusion ignored) and its variance across the views is taken, as
`cost_volume.point_colour_stats` does (with `--patch-px`, at its 5-tap cross, the variance averaged over the taps).
Prints the mean variance per offset and the share of pixels whose variance at the surface is below the variance in
front of it.

    .venv/bin/python scripts/photo_consistency.py --data data/val [--scenes 6] [--settings left_lmr stereo_mid] \
        [--patch-px 1]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from occupancy import metrics
from occupancy.data import head_pose_index, load_dataset, setting_cameras
from occupancy.evaluate import METRIC_VOXEL_SIZE
from occupancy.model.cost_volume import point_colour_stats, point_colour_taps
from occupancy.model.network import prepare_views

OFFSETS_MM = (-40, -30, -20, -10, -5, 0, 5)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/val")
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--settings", nargs="+", default=["left_lmr", "stereo_mid"])
    ap.add_argument("--patch-px", type=float, default=0.0, help="0: the point's pixel; r: a 5-tap cross, r px apart")
    args = ap.parse_args()
    taps = len(point_colour_taps(args.patch_px))
    scenes = load_dataset(args.data, "all")[: args.scenes]
    for setting in args.settings:
        variances = []
        for scene in scenes:
            names = setting_cameras(scene, setting)
            cams = [scene.camera(n) for n in names]
            views = prepare_views(cams, [scene.rgb(n) for n in names], cams[0].width, cams[0].height)
            target = scene.find("head_rgbd", head_pose_index(scene, "mid"))[0]
            camera, sensor = scene.camera(target), scene.depth(target)
            obj = metrics.sensor_masks(camera, sensor, scene.grid.sub_grid(voxel_size=METRIC_VOXEL_SIZE))["object"]
            vi, ui = np.nonzero(obj)
            uv = np.stack([ui, vi], axis=1).astype(np.float64)
            z = sensor[vi, ui].astype(np.float64)
            per_offset = []
            for offset_mm in OFFSETS_MM:
                points = torch.from_numpy(camera.backproject(uv, z + offset_mm / 1000.0)).float()
                stats = point_colour_stats(points, views.images, views.projection, views.image_size, args.patch_px)
                per_offset.append(stats[:, 3 * taps : 6 * taps].mean(dim=1).numpy())
            variances.append(np.stack(per_offset))
        v = np.concatenate(variances, axis=1)
        at_surface = v[OFFSETS_MM.index(0)]
        means = ", ".join(f"{o} mm {1e4 * v[k].mean():.2f}" for k, o in enumerate(OFFSETS_MM))
        print(f"{setting}, patch {args.patch_px:g} px: {v.shape[1]} object pixels")
        print(f"  mean RGB variance x 1e4 by z offset from the surface: {means}")
        for k, o in enumerate(OFFSETS_MM):
            if o < 0:
                share = (at_surface < v[k]).mean()
                print(f"  variance at the surface below the variance {-o} mm in front: {share:.3f}")


if __name__ == "__main__":
    main()
