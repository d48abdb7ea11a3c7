"""InferenceResult -> the response body: JSON with arrays in the array form, or one .npz (no base64)."""

from __future__ import annotations

import base64
import io
import json

import numpy as np

from service.arrays import encode_array
from service.engine_adapter import InferenceResult

NPZ_MEDIA_TYPE = "application/x-npz"
VOXEL_KEYS = ("state", "alpha", "visibility", "occupied_points")


def _meta(result: InferenceResult, request_id: str, model: dict) -> dict:
    out = {
        "request_id": request_id,
        "frame_id": result.prepared.frame_id,
        "model": model,
        "cameras": result.cameras,
        "depth": [],
        "timing_ms": {k: round(float(v), 3) for k, v in result.timing_ms.items()},
    }
    if result.voxels is not None:
        out["voxels"] = {"grid": result.voxels["grid"].to_dict(), "threshold": result.voxels["threshold"]}
    for d in result.depth:
        cam = d["camera"]
        out["depth"].append(
            {"index": d["index"], "width": cam.width, "height": cam.height, "center_world": cam.center_world.tolist()}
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
            "data": base64.b64encode(result.mesh_ply).decode(),
            "bytes": len(result.mesh_ply),
        }
    return json.dumps(out, separators=(",", ":")).encode()


def render_npz(result: InferenceResult, request_id: str, model: dict) -> bytes:
    """Keys: voxels_<state|alpha|visibility|occupied_points>, depth_<j>, depth_<j>_rgb, points_alpha, points_inside,
    mesh_ply (uint8 bytes of the PLY file), meta (a JSON string: geometry, timing, request id, frame, cameras)."""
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
