"""Time the signed distance field of the whole 60 x 80 x 30 workspace at 1 cm, beyond the occupancy it is built on.

    .venv/bin/python scripts/esdf_bench.py [--repeats 20] [--no-engine]

1. `occupancy.esdf.signed_distance` on a synthetic table-top grid (boxes on the table, 5 % occupied, plus an unseen
   band counted as occupied), one and two threads: wall-clock median and the CPU time of the one-thread run (which
   a busy machine inflates less than the wall clock).
2. With the engine (occupancy/models/default, one synthetic view): `OccupancyEngine.esdf` at 1 cm after a `voxels`
   call has computed the request's 1 cm alpha grid, i.e. threshold + unknown policy + the field + the crop; and the
   queries a planner makes on it (100,000 points, 10,000 spheres).
Prints the CPU's vector flags too, since the timings depend on them.
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from occupancy.esdf import DistanceField, signed_distance  # noqa: E402
from occupancy.grid import WorkspaceGrid  # noqa: E402

SHAPE = (60, 80, 30)
VOXEL = 0.01
CAP = 0.2


def cpu_flags() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "unknown"
    flags = set(re.findall(r"\b(avx2|avx512f|avx512_bf16)\b", text))
    model = re.search(r"model name\s*:\s*(.+)", text)
    return f"{model.group(1).strip() if model else '?'}; flags: {' '.join(sorted(flags)) or 'none of avx2/avx512'}"


def table_top(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    occ = np.zeros(SHAPE, bool)
    while occ.mean() < 0.05:
        x, y = rng.integers(0, SHAPE[0] - 8), rng.integers(0, SHAPE[1] - 8)
        sx, sy, sz = rng.integers(3, 9), rng.integers(3, 9), rng.integers(3, 15)
        occ[x : x + sx, y : y + sy, :sz] = True
    occ[:, :4, 20:] = True  # a band no view sees, counted as occupied (unknown_as="occupied")
    return occ


def timed(fn, repeats: int) -> tuple[float, float]:
    """(median wall ms, median CPU ms) over `repeats` calls after one warm-up."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        wall.append(1000 * (time.perf_counter() - t0))
        cpu.append(1000 * (time.process_time() - c0))
    return statistics.median(wall), statistics.median(cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--no-engine", action="store_true", help="only the synthetic grid (no model load)")
    args = ap.parse_args()
    print(f"CPU: {cpu_flags()}")
    occ = table_top()
    print(f"grid {SHAPE[0]}x{SHAPE[1]}x{SHAPE[2]} at {VOXEL:g} m, {occ.mean():.1%} occupied, cap {CAP:g} m")
    for threads in (1, 2):
        wall, cpu = timed(lambda t=threads: signed_distance(occ, VOXEL, CAP, threads=t), args.repeats)
        print(f"signed_distance, {threads} thread(s): {wall:.1f} ms wall (median), {cpu:.1f} ms CPU")
    wall, cpu = timed(lambda: signed_distance(occ, VOXEL, CAP, gradient=False), args.repeats)
    print(f"signed_distance without the gradient, 1 thread: {wall:.1f} ms wall, {cpu:.1f} ms CPU")
    grid = WorkspaceGrid((-0.3, -0.4, 0.0), (0.3, 0.4, 0.3), VOXEL)
    field = DistanceField(grid, grid, *signed_distance(occ, VOXEL, CAP), 0.5, CAP, "occupied")
    rng = np.random.default_rng(1)
    pts = rng.uniform(grid.origin, grid.extent_max, (100_000, 3))
    wall, _ = timed(lambda: field.at(pts), max(3, args.repeats // 4))
    print(f"100,000 point queries (distance + gradient): {wall:.1f} ms")
    centres, radii = pts[:10_000], rng.uniform(0.0, 0.1, 10_000)
    wall, _ = timed(lambda: field.clearance(centres, radii), args.repeats)
    print(f"10,000 sphere clearances: {wall:.1f} ms")
    if args.no_engine:
        return
    sys.path.insert(0, str(REPO / "tests"))
    from request_builders import synthetic_view

    from occupancy.engine import OccupancyEngine, SourceView, camera_from_request, decode_image

    engine = OccupancyEngine(threads=2)
    png, cam = synthetic_view(64, 36, seed=0)
    view = SourceView(
        decode_image(png, "view"), camera_from_request(cam["K"], cam["width"], cam["height"], cam["T_world_cam"])
    )
    scene = engine.encode([view])
    t0 = time.perf_counter()
    engine.voxels(scene, voxel_size=VOXEL, encodings=("state_u8",))
    voxels_ms = 1000 * (time.perf_counter() - t0)

    def field_once():
        scene.cache = {k: v for k, v in scene.cache.items() if k[0] != "esdf"}  # keep the alpha, drop the field
        return engine.esdf(scene, voxel_size=VOXEL, max_distance=CAP)

    wall, cpu = timed(field_once, args.repeats)
    f = field_once()
    print(
        f"engine (threads={engine.threads}): occupancy at 1 cm {voxels_ms:.0f} ms; then esdf {f.grid.shape} "
        f"{wall:.1f} ms wall (median), {cpu:.1f} ms CPU; {float((f.distance < 0).mean()):.1%} of voxels inside"
    )


if __name__ == "__main__":
    main()
