"""The work-cell setting per scene, grouped by how many static cameras a scene has: a script that prints figures.

    .venv/bin/python scripts/static_cameras_by_count.py --data data/heldout3 data/rigs [--split eval] [--limit 10] \
        [--served occupancy/models/default] [--onnx-precision int8] [--threads 2]

For every scene, the served model's depth MAE at the head RGB-D target (the mid pose) with the static cameras' colour
images as the only sources (`static_only`) and with three eye views (`left_n3`), as `occupancy eval` scores them
(the `mae_depth_head_m` figure of its rows). Then, per count of static cameras, both settings pooled over those
scenes' pixels and their ratio: the acceptance line's ratio for scenes with one fixed camera and for scenes with more.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

from occupancy.data import load_dataset, setting_cameras, setting_source_cameras
from occupancy.engine import OccupancyEngine
from occupancy.evaluate import METRIC_VOXEL_SIZE, ServedPredictor, Totals, evaluate_prediction
from occupancy.model_files import DEFAULT_MODEL_DIR

SETTINGS = ("static_only", "left_n3")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--split", default="eval")
    ap.add_argument("--limit", type=int, default=10)
    ap.add_argument("--served", default=str(DEFAULT_MODEL_DIR))
    ap.add_argument("--onnx-precision", default="int8", choices=("auto", "fp32", "int8"))
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    engine = OccupancyEngine(args.served, threads=args.threads, onnx_precision=args.onnx_precision)
    predictor = ServedPredictor(engine)
    for data in args.data:
        scenes = load_dataset(data, args.split, limit=args.limit)
        metric_grid = scenes[0].grid.sub_grid(voxel_size=METRIC_VOXEL_SIZE)
        by_count: dict[int, dict[str, Totals]] = defaultdict(lambda: {s: Totals() for s in SETTINGS})
        print(f"{data} ({args.split} split, {len(scenes)} scenes): depth MAE at the head RGB-D target, mm")
        for scene in scenes:
            count = len(setting_cameras(scene, "static_only"))
            maes = {}
            for setting in SETTINGS:
                sources = setting_cameras(scene, setting)
                pred = predictor.predict(scene, sources, metric_grid, setting_source_cameras(scene, setting))
                totals = Totals()
                evaluate_prediction(scene, sources, pred, metric_grid, engine.sample_spacing, totals, psnr=False)
                by_count[count][setting].merge(totals)
                maes[setting] = 1000 * totals.mean("mae_depth_head_m")
            print(
                f"  {scene.root.name}: {count} static camera(s); static only {maes['static_only']:.1f}, "
                f"3 eye views {maes['left_n3']:.1f}"
            )
        for count in sorted(by_count):
            static, eyes = (1000 * by_count[count][s].mean("mae_depth_head_m") for s in SETTINGS)
            print(
                f"  pooled, scenes with {count} static camera(s): static only {static:.1f}, 3 eye views {eyes:.1f}; "
                f"ratio {static / eyes:.2f}"
            )
        several = {s: Totals() for s in SETTINGS}
        for count, totals in by_count.items():
            if count > 1:
                for s in SETTINGS:
                    several[s].merge(totals[s])
        static, eyes = (1000 * several[s].mean("mae_depth_head_m") for s in SETTINGS)
        print(
            f"  pooled, scenes with 2 or more: static only {static:.1f}, 3 eye views {eyes:.1f}; "
            f"ratio {static / eyes:.2f}"
        )


if __name__ == "__main__":
    main()
