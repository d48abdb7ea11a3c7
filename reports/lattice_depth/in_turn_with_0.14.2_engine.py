"""The standard request in turn with the two engine functions 0.14.2 shipped with (commit 7d35705), in one process:
the jump field from scipy's distance_transform_cdt and the depth map marched at every pixel
(`OccupancyEngine.depth_every_pixel`), against the current
`render.skip_samples` and `OccupancyEngine._depth_marched`. On each of the first N eval scenes of data/sim, 2
warm-up requests, then 6 pairs, the order alternating; prints the medians and the median of the pairs' ratios.

    .venv/bin/python reports/lattice_depth/in_turn_with_0.14.2_engine.py 10
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy import ndimage  # noqa: E402

from occupancy import bench, render  # noqa: E402
from occupancy.data import load_dataset  # noqa: E402
from occupancy.engine import OccupancyEngine  # noqa: E402
from occupancy.model_files import DEFAULT_MODEL_DIR  # noqa: E402


def skip_samples_0_14_2(active: torch.Tensor, voxel_size: float, spacing: float) -> torch.Tensor:
    dist = ndimage.distance_transform_cdt(~active.numpy(), metric="chessboard").astype(np.float32)
    return torch.from_numpy(np.floor(np.maximum(dist - render.SKIP_MARGIN_VOXELS, 0.0) * (voxel_size / spacing)))


def main(scene_count: int) -> None:
    engine = OccupancyEngine(DEFAULT_MODEL_DIR, threads=2)
    versions = {
        "0.14.2": (skip_samples_0_14_2, OccupancyEngine.depth_every_pixel),  # 0.14.2 marched every pixel
        "now": (render.skip_samples, OccupancyEngine._depth_marched),
    }
    totals: dict[str, list[float]] = {name: [] for name in versions}
    stages: dict[str, dict[str, list[float]]] = {name: {"visibility": [], "depth": []} for name in versions}
    for scene in load_dataset("data/sim", "eval", limit=scene_count):
        request, depth_cam, points = bench.standard_inputs(engine, scene)
        for _ in range(2):
            bench.standard_request(engine, request, depth_cam, points)
        for i in range(6):
            for name in list(versions) if i % 2 else list(versions)[::-1]:
                render.skip_samples, OccupancyEngine._depth_marched = versions[name]
                timing = bench.standard_request(engine, request, depth_cam, points)[0]
                totals[name].append(timing["total"])
                for stage, times in stages[name].items():
                    times.append(timing[stage])
    for name in versions:
        parts = ", ".join(f"{stage} {np.median(times):.1f} ms" for stage, times in stages[name].items())
        print(f"{name:7s} total {np.median(totals[name]):.1f} ms ({parts})")
    ratio = np.median(np.divide(totals["0.14.2"], totals["now"]))
    print(f"0.14.2 / now, median of {len(totals['now'])} pairs: {ratio:.3f}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 10)
