"""The bench's standard request served by two model folders in one process, alternated: a script that prints figures.

    .venv/bin/python scripts/paired_request.py MODEL_A MODEL_B [--pairs 20] [--data data/sim] [--threads 2]

Each pair runs the request once with each folder, A first in even pairs and B first in odd ones, so that neither
folder always runs right after the other; then per stage the medians of each and the median of the pairs' B / A
ratios. On a shared host whose speed drifts within minutes, the paired ratio resolves a few per cent where two
separate bench runs do not (`occupancy bench --against` runs its pairs in one order).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from occupancy.openmp import prefer_passive_workers

prefer_passive_workers()  # before torch loads, as `occupancy bench` does

import numpy as np  # noqa: E402

from occupancy.bench import STAGES, bench_scenes, cpu_description, png_views, request_cameras, standard_request  # noqa: E402
from occupancy.engine import OccupancyEngine  # noqa: E402

WARM_UPS = 6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model_a")
    ap.add_argument("model_b")
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--data", default=None, help="dataset (default: one simulated scene)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="paired-request-") as workdir:
        scene = bench_scenes(args.data, Path(workdir))[0][0]
        a = OccupancyEngine(Path(args.model_a), threads=args.threads)
        b = OccupancyEngine(Path(args.model_b), threads=args.threads)
        names, depth_cam = request_cameras(scene)
        request = png_views(scene, names)
        lo, hi = np.asarray(a.workspace.bounds_min), np.asarray(a.workspace.bounds_max)
        points = np.random.default_rng(0).uniform(lo, hi, (10_000, 3))
        print(f"CPU: {cpu_description()}; threads {args.threads}; scene {scene.root.name}")
        print(f"A: {a.manifest['name']} {a.manifest['version']} from {args.model_a}")
        print(f"B: {b.manifest['name']} {b.manifest['version']} from {args.model_b}")
        for _ in range(WARM_UPS):
            standard_request(a, request, depth_cam, points)
            standard_request(b, request, depth_cam, points)
        runs_a, runs_b = [], []
        for i in range(args.pairs):
            order = ((a, runs_a), (b, runs_b)) if i % 2 == 0 else ((b, runs_b), (a, runs_a))
            for engine, runs in order:
                runs.append(standard_request(engine, request, depth_cam, points)[0])
    print(f"{args.pairs} pairs, alternated:")
    for stage in (*STAGES, "total", "mlp_points"):
        ta = np.array([t.get(stage, 0.0) for t in runs_a])
        tb = np.array([t.get(stage, 0.0) for t in runs_b])
        ratio = np.median(tb / np.maximum(ta, 1e-9))
        print(f"  {stage:11s} A median {np.median(ta):9.1f}  B median {np.median(tb):9.1f}  paired B / A {ratio:.3f}")


if __name__ == "__main__":
    main()
