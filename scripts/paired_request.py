"""The bench's standard request served by two model folders in one process, in turn: a script that prints figures.

    .venv/bin/python scripts/paired_request.py MODEL_A MODEL_B [--pairs 60] [--data data/sim] [--threads 2]

`occupancy bench --against`'s pairs (`bench.in_turn`: each folder first in every other pair) without the rest of
the bench, so that many of them fit in a minute: per stage the medians of each and the median of the pairs' B / A
ratios. On a shared host whose speed drifts within minutes, the paired ratio resolves a few per cent where two
separate bench runs do not.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from occupancy.openmp import prefer_passive_workers

prefer_passive_workers()  # before torch loads, as `occupancy bench` does

from occupancy.bench import (  # noqa: E402
    STAGES,
    bench_scenes,
    cpu_description,
    in_turn,
    standard_inputs,
    standard_request,
)
from occupancy.engine import OccupancyEngine  # noqa: E402

WARM_UPS = 6  # requests of each folder before the pairs (a new process's first ones run slower)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model_a")
    ap.add_argument("model_b")
    ap.add_argument("--pairs", type=int, default=60)
    ap.add_argument("--data", default=None, help="dataset (default: one simulated scene)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    a = OccupancyEngine(Path(args.model_a), threads=args.threads)
    b = OccupancyEngine(Path(args.model_b), threads=args.threads)
    with tempfile.TemporaryDirectory(prefix="paired-request-") as workdir:
        scene = bench_scenes(args.data, Path(workdir))[0][0]
        request, depth_cam, points = standard_inputs(a, scene)
    print(f"CPU: {cpu_description()}; threads {args.threads}; scene {scene.root.name}")
    print(f"A: {a.manifest['name']} {a.manifest['version']} from {args.model_a}")
    print(f"B: {b.manifest['name']} {b.manifest['version']} from {args.model_b}")
    for _ in range(WARM_UPS):
        for engine in (a, b):
            standard_request(engine, request, depth_cam, points)
    print(f"{args.pairs} pairs:")
    in_turn(a, b, request, depth_cam, points, args.pairs, STAGES, ("A", "B"))


if __name__ == "__main__":
    main()
