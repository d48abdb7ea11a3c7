"""Source-pose refinement against the true poses, per scene: a script that prints figures.

    .venv/bin/python scripts/pose_refinement_check.py --data data/sim --split eval --limit 10 \
        [--settings left_lmr left_n8] [--position-m 0.002] [--rotation-deg 0.3] [--table-plane]

For each scene and setting, the sources' poses are given exact and with `left_lmr_pose_error`'s error (2 mm /
0.3 degrees per view, seeded per scene and view), at the model's image size; for each, the refinement's status,
inlier matches, time, and the mean over the view pairs of the relative pose's rotation (degrees) and translation
(mm) error against the truth, before and after, and the mean over the views of the absolute error in the world.
Relative poses are what triangulation sees; absolute ones place the answer in the world. With `--table-plane` the
refinement also knows the table top (z = 0 of the simulated world).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from occupancy.bench import cpu_description
from occupancy.camera import rotation_angle_deg
from occupancy.data import load_dataset, setting_cameras, source_pose_error
from occupancy.model.network import prepare_views
from occupancy.model_files import DEFAULT_MODEL_DIR, load_manifest
from occupancy.pose_refinement import PosePrior, refine_views


def relative_errors(T_world_cams: list[np.ndarray], T_true: list[np.ndarray]) -> tuple[float, float]:
    """Mean over the view pairs of the relative pose's rotation (degrees) and translation (mm) error."""
    rot, trans = [], []
    for i in range(len(T_true)):
        for j in range(i + 1, len(T_true)):
            rel = np.linalg.inv(T_world_cams[i]) @ T_world_cams[j]
            D = np.linalg.inv(np.linalg.inv(T_true[i]) @ T_true[j]) @ rel
            rot.append(rotation_angle_deg(D))
            trans.append(1000.0 * np.linalg.norm(D[:3, 3]))
    return float(np.mean(rot)), float(np.mean(trans))


def absolute_errors(T_world_cams: list[np.ndarray], T_true: list[np.ndarray]) -> tuple[float, float]:
    """Mean over the views of the pose's rotation (degrees) and position (mm) error in the world."""
    D = [np.linalg.inv(t) @ T for T, t in zip(T_world_cams, T_true, strict=True)]
    return float(np.mean([rotation_angle_deg(d) for d in D])), float(
        np.mean([1000.0 * np.linalg.norm(T[:3, 3] - t[:3, 3]) for T, t in zip(T_world_cams, T_true, strict=True)])
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="eval")
    ap.add_argument("--limit", type=int, default=10)
    ap.add_argument("--settings", nargs="+", default=["left_lmr", "left_n8"])
    ap.add_argument("--position-m", type=float, default=PosePrior().position_m)
    ap.add_argument("--rotation-deg", type=float, default=PosePrior().rotation_deg)
    ap.add_argument(
        "--table-plane", action="store_true", help="give the refinement the table top (the plane z = 0 of the world)"
    )
    args = ap.parse_args()
    prior = PosePrior(args.position_m, args.rotation_deg, (0.0, 0.0, 1.0, 0.0) if args.table_plane else None)
    image = load_manifest(DEFAULT_MODEL_DIR)["image"]
    width, height = image["width"], image["height"]
    plane = "the table plane z = 0" if args.table_plane else "no table plane"
    print(f"CPU: {cpu_description()}; prior {1000 * prior.position_m:g} mm / {prior.rotation_deg:g} deg, {plane}")
    for setting in args.settings:
        times, before, after, abs_before, abs_after = [], [], [], [], []
        for scene in load_dataset(args.data, args.split, limit=args.limit):
            names = setting_cameras(scene, setting)
            truth = [scene.camera(n).T_world_cam for n in names]
            images = [scene.rgb(n) for n in names]
            cells = []
            for label, error in (("exact", False), ("off", True)):
                cams = [scene.camera(n) for n in names]
                if error:
                    cams = [c.perturbed(source_pose_error(scene, n)) for c, n in zip(cams, names, strict=True)]
                views = prepare_views(cams, images, width, height)
                t0 = time.perf_counter()
                refined, result = refine_views(views, prior)
                ms = 1000.0 * (time.perf_counter() - t0)
                times.append(ms)
                given_err = relative_errors([c.T_world_cam for c in views.cameras], truth)
                refined_err = relative_errors([c.T_world_cam for c in refined.cameras], truth)
                if error:
                    before.append(given_err)
                    after.append(refined_err)
                    abs_before.append(absolute_errors([c.T_world_cam for c in views.cameras], truth))
                    abs_after.append(absolute_errors([c.T_world_cam for c in refined.cameras], truth))
                cells.append(
                    f"{label}: {result.status} {min(result.matches)}-{max(result.matches)} matches {ms:.0f} ms, "
                    f"{given_err[0]:.3f} deg / {given_err[1]:.2f} mm -> {refined_err[0]:.3f} deg / "
                    f"{refined_err[1]:.2f} mm"
                )
            print(f"{setting} {scene.root.name} ({len(names)} views) | " + " | ".join(cells))
        b, a = np.mean(before, axis=0), np.mean(after, axis=0)
        ab, aa = np.mean(abs_before, axis=0), np.mean(abs_after, axis=0)
        print(
            f"{setting}: mean relative error with the pose error {b[0]:.3f} deg / {b[1]:.2f} mm -> {a[0]:.3f} deg / "
            f"{a[1]:.2f} mm; absolute {ab[0]:.3f} deg / {ab[1]:.2f} mm -> {aa[0]:.3f} deg / {aa[1]:.2f} mm; "
            f"refinement time median {np.median(times):.0f} ms, max {max(times):.0f} ms"
        )


if __name__ == "__main__":
    main()
