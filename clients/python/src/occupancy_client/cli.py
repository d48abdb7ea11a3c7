"""``python -m occupancy_client SCENE_DIR --url URL``: send a scene folder to a server and write what comes back.

Writes into --out: occupancy.npz (origin, voxel_size and the grid's encodings: state, alpha, visibility,
occupied_points; with occupied_points_pc2 the cloud's x, y, z and alpha as occupied_points_pc2_xyz and
occupied_points_pc2_alpha), occupancy.bt (with octomap_bt: the OctoMap binary tree as the server wrote it),
depth/<camera>.png (16-bit millimetres, 0 = no surface; one per source camera, or per --depth-cameras), mesh.ply
and summary.json (request id, timing, echoed camera centres, warnings). Warns when the echoed camera poses cannot
be right (camera far from the workspace, below the table, or looking away) and names the likely mix-up: inverted
poses or OpenGL camera axes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from occupancy_client.client import OccupancyClient
from occupancy_client.core import GRIDS, Voxels
from occupancy_client.encoding import encode_png
from occupancy_client.errors import OccupancyError
from occupancy_client.geometry import pose_warnings
from occupancy_client.protocol import VOXEL_ENCODINGS
from occupancy_client.views import default_cameras, read_scene, views_from_scene


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m occupancy_client", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("scene", help="scene folder (cameras.json + rgb/<camera>.png)")
    p.add_argument("--url", default="http://localhost:8000", help="server base URL (default %(default)s)")
    p.add_argument("--api-key", default=None, help="API key, when the server requires one")
    p.add_argument(
        "--cameras",
        nargs="+",
        default=None,
        help="source cameras (default: eye_left_07 eye_right_07, else the first head pose's eye cameras)",
    )
    p.add_argument(
        "--depth-cameras",
        nargs="*",
        default=None,
        help="cameras of the scene to render depth for (default: the source cameras; none: no depth)",
    )
    p.add_argument("--voxel-size", type=float, default=None, help="grid voxel edge in m (default: the model's)")
    p.add_argument("--encoding", nargs="+", choices=VOXEL_ENCODINGS, default=list(GRIDS), help="grid encodings")
    p.add_argument("--no-mesh", action="store_true", help="skip the PLY mesh")
    p.add_argument("--out", default=None, help="output folder (default: ./occupancy-<scene name>)")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds per HTTP request")
    return p


def run(args: argparse.Namespace) -> int:
    scene = read_scene(args.scene)
    names = args.cameras or default_cameras(scene)
    views = views_from_scene(scene.root, names)
    depth_names = names if args.depth_cameras is None else args.depth_cameras
    depth = [scene.camera(n) for n in depth_names]
    out = Path(args.out or f"occupancy-{scene.root.resolve().name}")
    with OccupancyClient(args.url, api_key=args.api_key, timeout=args.timeout) as client:
        result = client.occupancy(
            views,
            voxels=Voxels(encoding=tuple(args.encoding), voxel_size=args.voxel_size),
            depth=depth,
            mesh=not args.no_mesh,
            frame_id=scene.frame_id,
        )
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "request_id": result.request_id,
        "model": result.model,
        "frame_id": result.frame_id,
        "cameras": {c.name or str(c.index): c.center_world.tolist() for c in result.cameras},
        "timing_ms": result.timing_ms,
        "files": [],
    }
    g = result.grid
    if g is not None:
        arrays = {k: getattr(g, k) for k in ("state", "alpha", "visibility") if getattr(g, k) is not None}
        if g.points is not None:
            arrays["occupied_points"] = g.points
        if g.pointcloud2 is not None:
            arrays["occupied_points_pc2_xyz"] = g.pointcloud2.xyz()
            arrays["occupied_points_pc2_alpha"] = np.asarray(g.pointcloud2.points["alpha"])
        np.savez_compressed(out / "occupancy.npz", origin=g.bounds_min, voxel_size=np.float64(g.voxel_size), **arrays)
        summary["files"].append("occupancy.npz")
        if g.octomap_bt is not None:
            (out / "occupancy.bt").write_bytes(g.octomap_bt)
            summary["files"].append("occupancy.bt")
        line = f"grid {list(g.shape)} at {g.voxel_size:g} m"
        if g.state is not None or g.alpha is not None:
            occ = g.occupied
            line += f": {int(occ.sum())} occupied voxels"
            if g.visibility is not None:
                line += f" ({int((occ & (g.visibility == 0)).sum())} inferred, seen by no view)"
            if g.state is not None:
                line += f", {int(g.unknown.sum())} unknown"
            summary["occupied_voxels"] = int(occ.sum())
        elif g.points is not None or g.pointcloud2 is not None:
            count = len(g.points) if g.points is not None else g.pointcloud2.height * g.pointcloud2.width
            line += f": {count} occupied voxels"
            summary["occupied_voxels"] = int(count)
        print(line)
    for name, d in zip(depth_names, result.depth, strict=True):
        path = out / "depth" / f"{name}.png"
        path.parent.mkdir(exist_ok=True)
        path.write_bytes(encode_png(d.to_millimetres()))
        summary["files"].append(f"depth/{name}.png")
        hit = np.isfinite(d.depth)
        print(
            f"depth {name}: {int(hit.sum())}/{hit.size} pixels hit"
            + (f", median {float(np.median(d.depth[hit])):.3f} m" if hit.any() else "")
        )
    if result.mesh_ply is not None:
        (out / "mesh.ply").write_bytes(result.mesh_ply)
        summary["files"].append("mesh.ply")
    warnings = pose_warnings(
        [c.T_world_cam for c in result.cameras],
        result.camera_centers,
        scene.bounds_min,
        scene.bounds_max,
        names=[c.name or f"views[{c.index}]" for c in result.cameras],
    )
    for w in warnings:
        print(f"WARNING: {w}", file=sys.stderr)
    summary["warnings"] = warnings
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    total = result.timing_ms.get("total")
    print(
        f"request {result.request_id}"
        + (f", {total:.0f} ms on the server" if total is not None else "")
        + f"; wrote {', '.join(summary['files'])} to {out}"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except OccupancyError as e:
        print(f"error: {e}", file=sys.stderr)
        for fe in e.errors:
            print(f"  {fe}", file=sys.stderr)
        return 2
    except (ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
