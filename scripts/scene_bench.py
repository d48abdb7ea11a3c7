"""Encode once, query many: point, distance and collision queries on a cached scene against the same POST /occupancy.

    .venv/bin/python scripts/scene_bench.py [--url http://127.0.0.1:8000] [--scene data/sim/scene_0000]
                                            [--n 1000] [--repeats 10] [--serve-arg=--threads --serve-arg=1]

Without --url it starts `occupancy serve` on a free loopback port (and stops it). Views: the scene folder's default
two eye cameras (`views_from_scene`), else one synthetic view. Three queries of `--n` points or spheres each:
alpha at points (`outputs.points`), distance and gradient at points (`outputs.esdf` with `encoding: []`, 1 cm
field of the whole workspace) and sphere clearances (`outputs.collision`, radii 1..5 cm). Each is timed through the
Python client, end to end (request building, HTTP, server, decoding), as POST /occupancy (the views sent and encoded
every time) and as POST /scenes/{id}/query on one cached scene: the first query on the scene (it computes and
caches the grids the query needs) and then the median of `--repeats`. Prints a table and the speed-ups.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "scripts"))

from load_test import start_server, stop_server  # noqa: E402

from occupancy_client import OccupancyClient, View, views_from_scene  # noqa: E402
from occupancy_client.protocol import look_at  # noqa: E402


def source_views(scene: Path | None) -> list[View]:
    if scene is not None and (scene / "cameras.json").exists():
        return views_from_scene(scene)
    w, h = 384, 216
    f = 0.5 * w / np.tan(np.deg2rad(35))
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    rgb = np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)
    return [View.from_array(rgb, K, T_world_cam=look_at(np.array([-0.7, 0.0, 0.55]), np.array([0.0, 0.0, 0.1])))]


def queries(n: int) -> dict[str, dict]:
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.3, -0.4, 0.0], [0.3, 0.4, 0.3], (n, 3))
    spheres = np.concatenate([pts, rng.uniform(0.01, 0.05, (n, 1))], axis=1)
    return {
        "points (alpha)": {"points": pts},
        "distance (esdf points)": {"esdf": {"encoding": [], "points": pts, "voxel_size": 0.01}},
        "collision (spheres)": {"collision": spheres},
    }


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return 1000.0 * (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default=None, help="a running server (default: start one)")
    ap.add_argument("--api-key", default=None)
    ap.add_argument("--scene", type=Path, default=REPO / "data" / "sim" / "scene_0000")
    ap.add_argument("--n", type=int, default=1000, help="points or spheres per query")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--serve-arg", action="append", default=[], help="passed to `occupancy serve` (repeatable)")
    args = ap.parse_args()
    proc = None
    url = args.url
    if url is None:
        log = Path(tempfile.mkdtemp()) / "scene_bench_server.log"
        proc, url = start_server(args.serve_arg, args.api_key, log)
    try:
        views = source_views(args.scene)
        with OccupancyClient(url, api_key=args.api_key, timeout=120) as client:
            info = client.model()
            print(f"server {url}: model {info.name} {info.version}, {len(views)} view(s), {args.n} points/spheres")
            t0 = time.perf_counter()
            scene = client.create_scene(views)
            create_ms = 1000.0 * (time.perf_counter() - t0)
            mb = scene.ref.memory_bytes / 1e6
            print(f"POST /scenes: {create_ms:.0f} ms, {mb:.2f} MB, instance {scene.ref.instance}")
            rows = []
            with scene:
                for name, kw in queries(args.n).items():
                    stateless = [
                        timed(lambda kw=kw: client.occupancy(views, voxels=None, **kw))
                        for _ in range(max(3, args.repeats // 3))
                    ]
                    first = timed(lambda kw=kw: scene.query(**kw))
                    cached = [timed(lambda kw=kw: scene.query(**kw)) for _ in range(args.repeats)]
                    rows.append((name, statistics.median(stateless), first, statistics.median(cached)))
        print(f"\n{'query':<24} {'POST /occupancy':>16} {'scene, 1st':>11} {'scene, median':>14} {'speed-up':>9}")
        for name, stateless, first, cached in rows:
            print(f"{name:<24} {stateless:>13.1f} ms {first:>8.1f} ms {cached:>11.1f} ms {stateless / cached:>8.1f}x")
        worst = min(s / c for _, s, _, c in rows)
        print(f"\nslowest speed-up {worst:.1f}x (target >= 10x)")
    finally:
        if proc is not None:
            stop_server(proc)


if __name__ == "__main__":
    main()
