"""Depth error of one model with the left eye at three head poses, for several pans of the two side poses: a
script that prints figures.

    .venv/bin/python scripts/head_pose_sweep.py --model occupancy/models/default/model.pt --data data/val \
        [--split all] [--offsets 1 2 3 4 5 6 7] [--threads 2] [--precision auto]

Offset k puts the side views at head poses mid - k and mid + k (k = 7 on the 15-pose rig is the evaluation's
L+M+R, the ends of the scan). Each line gives the pooled figures of `occupancy eval` (depth MAE on object pixels,
on pixels hidden from the source views, IoU, completeness) and, per scene, the change of the depth MAE against the
eye pair at the mid pose (mean, standard error, scenes lower). The first line is the eye pair itself; the others
name the side poses' turn from the mid pose and the distance the eye moves to each.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from occupancy.data import load_dataset
from occupancy.evaluate import pooled, scene_depth_mae, scene_totals, summarize
from occupancy.metrics import paired_change
from occupancy.model.network import load_checkpoint
from occupancy.precision import PRECISIONS, resolve_precision


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="all")
    ap.add_argument("--offsets", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6, 7])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--precision", choices=PRECISIONS, default="auto", help="of the renderer MLP")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    scenes = load_dataset(args.data, args.split)
    mid = scenes[0].num_head_poses // 2
    bad = [k for k in args.offsets if not 1 <= k <= mid]
    if bad:
        ap.error(f"--offsets: each in 1..{mid} for {scenes[0].num_head_poses} head poses, got {bad}")
    net, ckpt = load_checkpoint(args.model)
    precision = resolve_precision(args.precision, torch.device("cpu"))
    eye_cams = [scenes[0].camera(scenes[0].find("eye_left", i)[0]) for i in range(2 * mid + 1)]

    def turn_and_shift(k: int) -> tuple[float, float]:
        """Angle (deg) between the optical axes, and distance (m) between the centres, of poses mid and mid + k."""
        axis_mid, axis_k = eye_cams[mid].T_world_cam[:3, 2], eye_cams[mid + k].T_world_cam[:3, 2]
        turn_deg = float(np.degrees(np.arccos(np.clip(float(axis_mid @ axis_k), -1.0, 1.0))))
        return turn_deg, float(np.linalg.norm(eye_cams[mid].center_world - eye_cams[mid + k].center_world))

    print(
        f"{args.model} (step {ckpt.get('step', '?')}) on {len(scenes)} scenes of {args.data} ({args.split}), "
        f"renderer MLP in {precision}"
    )

    def report(label: str, per_scene: list, base_mae=None) -> None:
        figures = summarize(pooled(per_scene))
        line = (
            f"{label:44s} depth {figures['mae_depth_m'] * 1000:6.2f} mm, "
            f"occluded {figures['mae_occluded_m'] * 1000:6.2f} mm, IoU {figures['iou']:.3f}, "
            f"completeness {100 * figures['completeness']:5.1f} %"
        )
        if base_mae is not None:
            line += f"; against the pair: {paired_change(base_mae, scene_depth_mae(per_scene))}"
        print(line, flush=True)

    stereo = scene_totals(net, scenes, precision, "stereo_mid")
    report("left + right eye, mid", stereo)
    base_mae = scene_depth_mae(stereo)
    for k in args.offsets:
        poses = (mid - k, mid, mid + k)
        per_scene = scene_totals(
            net, scenes, precision, sources_of=lambda s, p=poses: [s.find("eye_left", i)[0] for i in p]
        )
        turn_deg, shift_m = turn_and_shift(k)
        report(f"left eye, poses {poses} ({turn_deg:4.1f} deg, {100 * shift_m:3.1f} cm)", per_scene, base_mae)


if __name__ == "__main__":
    main()
