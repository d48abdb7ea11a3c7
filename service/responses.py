"""InferenceResult -> the response body: JSON with arrays in the array form, or one .npz (no base64)."""

from __future__ import annotations

import io
import json

import numpy as np

from occupancy_client.protocol import b64encode, encode_array
from occupancy_service.engine_adapter import InferenceResult

NPZ_MEDIA_TYPE = "application/x-npz"
VOXEL_KEYS = ("state", "alpha", "visibility", "occupied_points")


def _grid(grid, frame) -> dict:
    """A grid's geometry (workspace frame) and its pose in the response's frame."""
    return {**grid.to_dict(), "T_frame_grid": frame.grid_pose(grid.origin).tolist()}


def _field_meta(field, frame) -> dict:
    """How a distance field was computed: its grid, threshold, cap and unknown-voxel policy."""
    return {
        "voxel_size": field.grid.voxel_size,
        "grid": _grid(field.grid, frame),
        "occupancy_grid": _grid(field.source, frame),
        "threshold": field.threshold,
        "max_distance": field.max_distance,
        "unknown_as": field.unknown_as,
    }


def _arrays(result: InferenceResult) -> dict[str, np.ndarray]:
    """The response's arrays by npz key (JSON places each under its section: esdf_points_distance ->
    esdf.points.distance)."""
    arrays: dict[str, np.ndarray] = {}
    if result.esdf is not None:
        if "distance_f32" in result.esdf_encodings:
            arrays["esdf_distance"] = result.esdf.distance.astype(np.float32)
        if "gradient_f32" in result.esdf_encodings:
            arrays["esdf_gradient"] = result.esdf.gradient.astype(np.float32)
        if result.esdf_points is not None:
            distance, gradient, inside = result.esdf_points
            arrays["esdf_points_distance"] = distance.astype(np.float32)
            arrays["esdf_points_gradient"] = gradient.astype(np.float32)
            arrays["esdf_points_inside"] = inside.astype(bool)
    if result.collision is not None:
        arrays["collision_clearance"] = result.collision.clearance.astype(np.float32)
        arrays["collision_flag"] = result.collision.colliding.astype(bool)
        arrays["collision_inside"] = result.collision.inside.astype(bool)
    return arrays


def _meta(result: InferenceResult, request_id: str, model: dict) -> dict:
    frame = result.prepared.frame
    out = {
        "request_id": request_id,
        "frame_id": result.prepared.frame_id,
        "T_frame_workspace": None if frame.is_identity else frame.T_frame_workspace.tolist(),
        "model": model,
        "cameras": result.cameras,
        "depth": [],
        "timing_ms": {k: round(float(v), 3) for k, v in result.timing_ms.items()},
    }
    if result.voxels is not None:
        out["voxels"] = {"grid": _grid(result.voxels["grid"], frame), "threshold": result.voxels["threshold"]}
        if result.voxels.get("pointcloud2") is not None:
            out["voxels"]["occupied_points_pc2"] = result.voxels["pointcloud2"].header()
        if result.voxels.get("octomap_bt") is not None:
            bt = result.voxels["octomap_bt"]
            out["voxels"]["octomap"] = {
                "format": "bt",
                "resolution": result.voxels["grid"].voxel_size,
                "bytes": len(bt),
            }
    if result.esdf is not None:
        out["esdf"] = _field_meta(result.esdf, frame)
    if result.collision is not None:
        out["collision"] = _field_meta(result.collision.field, frame)
    for d in result.depth:
        cam = d["camera"]
        out["depth"].append(
            {"index": d["index"], "width": cam.width, "height": cam.height, "center_world": d["center"].tolist()}
        )
    return out


def render_json(result: InferenceResult, request_id: str, model: dict) -> bytes:
    out = _meta(result, request_id, model)
    if result.voxels is not None:
        for k in VOXEL_KEYS:
            if result.voxels[k] is not None:
                out["voxels"][k] = encode_array(result.voxels[k])
    for entry, d in zip(out["depth"], result.depth, strict=True):
        entry["depth"] = encode_array(d["depth"].astype(np.float32))
        if d["rgb"] is not None:
            entry["rgb"] = encode_array(d["rgb"].astype(np.uint8))
    if result.points_alpha is not None:
        out["points"] = {
            "alpha": encode_array(result.points_alpha.astype(np.float32)),
            "inside": encode_array(result.points_inside.astype(bool)),
        }
    if result.mesh_ply is not None:
        out["mesh"] = {
            "format": "ply",
            "data": b64encode(result.mesh_ply),
            "bytes": len(result.mesh_ply),
        }
    if result.voxels is not None:
        if result.voxels.get("pointcloud2") is not None:
            out["voxels"]["occupied_points_pc2"]["data"] = b64encode(result.voxels["pointcloud2"].data)
        if result.voxels.get("octomap_bt") is not None:
            out["voxels"]["octomap"]["data"] = b64encode(result.voxels["octomap_bt"])
    for key, a in _arrays(result).items():
        section, _, name = key.partition("_")
        if name.startswith("points_"):  # esdf_points_distance -> esdf.points.distance
            out[section].setdefault("points", {})[name[len("points_") :]] = encode_array(a)
        else:
            out[section][name] = encode_array(a)
    return json.dumps(out, separators=(",", ":")).encode()


def render_npz(result: InferenceResult, request_id: str, model: dict) -> bytes:
    """Keys: voxels_<state|alpha|visibility|occupied_points>, voxels_occupied_points_pc2 and voxels_octomap_bt
    (uint8 bytes of the PointCloud2 buffer and of the .bt file), depth_<j>, depth_<j>_rgb, points_alpha,
    points_inside, mesh_ply (uint8 bytes of the PLY file), esdf_distance, esdf_gradient, esdf_points_distance,
    esdf_points_gradient, esdf_points_inside, collision_clearance, collision_flag, collision_inside, and meta (a JSON
    string: geometry, field settings, the PointCloud2 field table, timing, request id, frame, cameras)."""
    arrays: dict[str, np.ndarray] = {}
    if result.voxels is not None:
        for k in VOXEL_KEYS:
            if result.voxels[k] is not None:
                arrays[f"voxels_{k}"] = result.voxels[k]
    for d in result.depth:
        arrays[f"depth_{d['index']}"] = d["depth"].astype(np.float32)
        if d["rgb"] is not None:
            arrays[f"depth_{d['index']}_rgb"] = d["rgb"].astype(np.uint8)
    if result.points_alpha is not None:
        arrays["points_alpha"] = result.points_alpha.astype(np.float32)
        arrays["points_inside"] = result.points_inside.astype(bool)
    if result.mesh_ply is not None:
        arrays["mesh_ply"] = np.frombuffer(result.mesh_ply, np.uint8)
    if result.voxels is not None:
        if result.voxels.get("pointcloud2") is not None:
            arrays["voxels_occupied_points_pc2"] = np.frombuffer(result.voxels["pointcloud2"].data, np.uint8)
        if result.voxels.get("octomap_bt") is not None:
            arrays["voxels_octomap_bt"] = np.frombuffer(result.voxels["octomap_bt"], np.uint8)
    arrays.update(_arrays(result))
    arrays["meta"] = np.array(json.dumps(_meta(result, request_id, model)))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def wants_npz(accept: str | None) -> bool:
    """True when Accept names application/x-npz (q > 0) and application/json not with an equal or higher q."""
    if not accept:
        return False
    q: dict[str, float] = {}
    for part in accept.split(","):
        bits = [b.strip() for b in part.split(";")]
        media = bits[0].lower()
        weight = 1.0
        for b in bits[1:]:
            if b.startswith("q="):
                try:
                    weight = float(b[2:])
                except ValueError:
                    weight = 0.0
        q[media] = weight
    npz = q.get(NPZ_MEDIA_TYPE, 0.0)
    if npz <= 0:
        return False
    return q.get("application/json", -1.0) < npz
