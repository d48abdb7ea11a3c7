"""Fast paths against the reference path on eval scenes: a script that prints figures (not a test).

For each of the first `--scenes` eval scenes and each source setting, one request is encoded once; the 1 cm state
grid and the depth maps of the 4 paper viewpoints (3 static cameras, head RGB-D at the mid pose) are computed by
the fast and by the reference path (the MLP in fp32 at every voxel and every ray sample, whatever the fast path's
precision). Prints the occupied-voxel IoU and the mean |depth difference| over pixels where both hit, per request
and over all of them, and the MLP points of the fast voxel grid.

    .venv/bin/python scripts/fast_vs_reference.py [--scenes 4] [--precision auto] [--threads 2]
"""

from __future__ import annotations

import argparse

import numpy as np

from occupancy.data import head_pose_index, load_dataset, setting_cameras
from occupancy.engine import OccupancyEngine, SourceView
from occupancy.precision import PRECISIONS


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=None)
    p.add_argument("--data", default="data/sim")
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--settings", nargs="+", default=["left_lmr", "stereo_mid"])
    p.add_argument("--precision", choices=PRECISIONS, default="auto")
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args()
    engine = OccupancyEngine(args.model, threads=args.threads, precision=args.precision)
    print(
        f"MLP {engine.precision} (reference path {engine.reference_precision}), onnxruntime serves "
        f"{engine.served_graphs}"
    )
    ious, diffs, disagree = [], [], []
    for scene in load_dataset(args.data, "eval", limit=args.scenes):
        cams = [scene.camera(n) for n in scene.find("static_rgbd")]
        cams.append(scene.camera(scene.find("head_rgbd", head_pose_index(scene, "mid"))[0]))
        for setting in args.settings:
            views = [SourceView(scene.rgb(n), scene.camera(n)) for n in setting_cameras(scene, setting)]
            encoded = engine.encode(views)
            fast = engine.voxels(encoded, voxel_size=0.01, encodings=("state_u8",)).state == 1
            voxel_points = encoded.mlp_points
            ref = engine.voxels(encoded, voxel_size=0.01, encodings=("state_u8",), reference=True).state == 1
            ious.append((fast & ref).sum() / max((fast | ref).sum(), 1))
            row = []
            for cam in cams:
                d_fast = engine.depth(encoded, cam).depth_m
                d_ref = engine.depth(encoded, cam, reference=True).depth_m
                both = np.isfinite(d_fast) & np.isfinite(d_ref)
                row.append(np.abs(d_fast - d_ref)[both].mean())
                disagree.append(np.mean(np.isfinite(d_fast) != np.isfinite(d_ref)))
            diffs += row
            print(
                f"{scene.root.name} {setting:10s} occupied IoU {ious[-1]:.4f}; depth mean |diff| per camera "
                f"{', '.join(f'{1000 * d:.3f}' for d in row)} mm; fast voxels: MLP at {voxel_points} points"
            )
    print(
        f"\n{len(ious)} requests: occupied IoU min {min(ious):.4f}; depth mean |diff| {1000 * np.mean(diffs):.3f} mm, "
        f"max {1000 * max(diffs):.3f} mm over {len(diffs)} maps; hit/no-hit disagreement mean "
        f"{100 * np.mean(disagree):.3f} %, max {100 * max(disagree):.3f} %"
    )


if __name__ == "__main__":
    main()
