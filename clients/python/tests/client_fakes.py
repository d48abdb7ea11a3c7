"""A stand-in for the service's wire format (service/schemas.py, service/responses.py) behind httpx.MockTransport.

It checks the request the way the real service reads it (JSON or multipart, exactly one pose per camera) and answers
with arrays derived from the request, so tests can assert that what was sent is what came back. numpy + httpx only:
the no-torch subprocess test imports it too.
"""

from __future__ import annotations

import io
import json
from email.parser import BytesParser
from email.policy import HTTP

import httpx
import numpy as np

from occupancy_client.protocol import b64decode, b64encode, decode_array, encode_array

NPZ = "application/x-npz"


EYE = (-0.59, 0.03, 0.59)
CENTRE = (0.0, 0.0, 0.15)
K = np.array([[50.0, 0.0, 24.0], [0.0, 50.0, 13.5], [0.0, 0.0, 1.0]])


def parse_request(request: httpx.Request) -> tuple[dict, list[bytes]]:
    """(the JSON request without images, the image bytes per view) for either body variant."""
    media = request.headers["content-type"]
    body = request.content
    if media.startswith("multipart/form-data"):
        msg = BytesParser(policy=HTTP).parsebytes(b"Content-Type: " + media.encode() + b"\r\n\r\n" + body)
        parts = {p.get_param("name", header="content-disposition"): p for p in msg.iter_parts()}
        meta = json.loads(parts.pop("request").get_payload(decode=True))
        images = [parts.pop(f"image_{i}").get_payload(decode=True) for i in range(len(meta["views"]))]
        assert not parts, f"unexpected parts {sorted(parts)}"
        return meta, images
    assert media == "application/json", media
    meta = json.loads(body)
    images = [b64decode(v.pop("image")) for v in meta["views"]]
    return meta, images


def T_world_cam_of(cam: dict) -> np.ndarray:
    assert ("T_world_cam" in cam) != ("T_cam_world" in cam), "exactly one pose"
    if "T_world_cam" in cam:
        return np.asarray(cam["T_world_cam"], float)
    T = np.asarray(cam["T_cam_world"], float)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


OCTOMAP_BT = b"# Octomap OcTree binary file\nid OcTree\nsize 1\nres 0.1\ndata\n\x00\x00"


def field_meta(grid: dict, spec: dict) -> dict:
    """The echo of a distance field's settings (service/responses.py `_field_meta`), the defaults filled in."""
    return {
        "voxel_size": grid["voxel_size"],
        "grid": {**grid, "axis_order": "xyz"},
        "occupancy_grid": {**grid, "axis_order": "xyz"},
        "threshold": spec.get("threshold", 0.5),
        "max_distance": spec.get("max_distance", 0.2),
        "unknown_as": spec.get("unknown_as", "occupied"),
    }


def answer(request: httpx.Request, shape=(6, 5, 4), request_id: str | None = None) -> httpx.Response:
    """A 200 in the service's format: state/alpha/visibility derived from index arithmetic, depth = 1 m with a NaN
    corner, points alpha = x coordinate, mesh = a fixed PLY."""
    meta, images = parse_request(request)
    rid = request_id or request.headers.get("x-request-id", "rid-generated")
    outputs = meta.get("outputs") or {"voxels": {"encoding": ["state_u8"]}}
    cams = []
    for i, v in enumerate(meta["views"]):
        T = T_world_cam_of(v)
        cams.append(
            {
                "index": i,
                "name": v.get("name"),
                "center_world": T[:3, 3].tolist(),
                "T_world_cam": T.tolist(),
                "pose_given": "T_world_cam" if "T_world_cam" in v else "T_cam_world",
            }
        )
    body = {
        "request_id": rid,
        "frame_id": meta.get("frame_id", "world"),
        "model": {"name": "fake", "version": "0.0.0"},
        "cameras": cams,
        "depth": [],
        "timing_ms": {"total": 1.5, "images_bytes": float(sum(len(b) for b in images))},
    }
    arrays: dict[str, np.ndarray] = {}
    if outputs.get("voxels"):
        vx = outputs["voxels"]
        size = vx.get("voxel_size", 0.1)
        origin = vx.get("bounds_min", [-0.3, -0.4, 0.0])
        n = int(np.prod(shape))
        flat = np.arange(n)
        state = np.where(flat % 7 == 0, 1, np.where(flat % 11 == 0, 255, 0)).astype(np.uint8).reshape(shape)
        grids = {
            "state_u8": ("state", state),
            "alpha_f16": ("alpha", (flat / n).astype(np.float16).reshape(shape)),
            "visibility_u8": ("visibility", (flat % 3).astype(np.uint8).reshape(shape)),
        }
        body["voxels"] = {
            "grid": {"origin": origin, "voxel_size": size, "shape": list(shape), "axis_order": "xyz"},
            "threshold": vx.get("threshold", 0.5),
        }
        for e in vx["encoding"]:
            if e in grids:
                arrays[f"voxels_{grids[e][0]}"] = grids[e][1]
            elif e == "occupied_points":
                idx = np.argwhere(state == 1)
                arrays["voxels_occupied_points"] = (np.asarray(origin) + (idx + 0.5) * size).astype(np.float32)
            elif e == "occupied_points_pc2":  # x, y, z, alpha float32 rows, as the service packs them
                idx = np.argwhere(state == 1)
                rows = np.zeros((len(idx), 4), "<f4")
                rows[:, :3] = np.asarray(origin) + (idx + 0.5) * size
                rows[:, 3] = 0.75
                arrays["voxels_occupied_points_pc2"] = np.frombuffer(rows.tobytes(), np.uint8)
                body["voxels"]["occupied_points_pc2"] = {
                    "height": 1,
                    "width": len(idx),
                    "fields": [
                        {"name": n, "offset": 4 * i, "datatype": 7, "count": 1}
                        for i, n in enumerate(("x", "y", "z", "alpha"))
                    ],
                    "is_bigendian": False,
                    "point_step": 16,
                    "row_step": 16 * len(idx),
                    "is_dense": True,
                }
            elif e == "octomap_bt":
                bt = OCTOMAP_BT
                arrays["voxels_octomap_bt"] = np.frombuffer(bt, np.uint8)
                body["voxels"]["octomap"] = {"format": "bt", "resolution": size, "bytes": len(bt)}
    for j, d in enumerate(outputs.get("depth") or []):
        depth = np.ones((d["height"], d["width"]), np.float32)
        depth[0, 0] = np.nan
        arrays[f"depth_{j}"] = depth
        if d.get("rgb"):
            arrays[f"depth_{j}_rgb"] = np.full((d["height"], d["width"], 3), 7, np.uint8)
        body["depth"].append(
            {"index": j, "width": d["width"], "height": d["height"], "center_world": T_world_cam_of(d)[:3, 3].tolist()}
        )
    if outputs.get("points") is not None:
        pts = outputs["points"]
        pts = decode_array(pts) if isinstance(pts, dict) else np.asarray(pts, float)
        arrays["points_alpha"] = pts[:, 0].astype(np.float32)
        arrays["points_inside"] = np.abs(pts).max(1) < 1
    if outputs.get("mesh"):
        arrays["mesh_ply"] = np.frombuffer(b"ply\nformat binary_little_endian 1.0\nend_header\n", np.uint8)
    esdf, collision = outputs.get("esdf"), outputs.get("collision")
    settings = {}
    if esdf is not None:  # distance = flat index / 1000 - 0.01, gradient = +x; points: distance = their x
        size = esdf.get("voxel_size", 0.01)
        settings = {k: esdf[k] for k in ("voxel_size", "threshold", "max_distance", "unknown_as") if k in esdf}
        g = {"origin": esdf.get("bounds_min", [-0.3, -0.4, 0.0]), "voxel_size": size, "shape": list(shape)}
        body["esdf"] = field_meta(g, esdf)
        n = int(np.prod(shape))
        if "distance_f32" in esdf.get("encoding", ["distance_f32", "gradient_f32"]):
            arrays["esdf_distance"] = (np.arange(n) / 1000 - 0.01).astype(np.float32).reshape(shape)
        if "gradient_f32" in esdf.get("encoding", ["distance_f32", "gradient_f32"]):
            arrays["esdf_gradient"] = np.tile(np.float32([1, 0, 0]), (n, 1)).reshape(*shape, 3)
        if esdf.get("points") is not None:
            pts = esdf["points"]
            pts = decode_array(pts) if isinstance(pts, dict) else np.asarray(pts, float)
            arrays["esdf_points_distance"] = pts[:, 0].astype(np.float32)
            arrays["esdf_points_gradient"] = np.zeros((len(pts), 3), np.float32)
            arrays["esdf_points_inside"] = np.abs(pts).max(1) < 1
    if collision is not None:  # clearance = centre x - radius
        spec = {**settings, **{k: v for k, v in collision.items() if k != "spheres"}}
        g = {"origin": [-0.3, -0.4, 0.0], "voxel_size": spec.get("voxel_size", 0.01), "shape": list(shape)}
        body["collision"] = field_meta(g, spec)
        c = np.array([s["center"] for s in collision["spheres"]], float)
        r = np.array([s["radius"] for s in collision["spheres"]], float)
        arrays["collision_clearance"] = (c[:, 0] - r).astype(np.float32)
        arrays["collision_flag"] = arrays["collision_clearance"] < 0
        arrays["collision_inside"] = np.abs(c).max(1) < 1
    headers = {"x-request-id": rid}
    if request.headers.get("accept") == NPZ:
        buf = io.BytesIO()
        np.savez(buf, meta=np.array(json.dumps(body)), **arrays)
        return httpx.Response(200, content=buf.getvalue(), headers={**headers, "content-type": NPZ})
    for k, a in arrays.items():
        if k in ("voxels_occupied_points_pc2", "voxels_octomap_bt"):
            section = "occupied_points_pc2" if k.endswith("pc2") else "octomap"
            body["voxels"][section]["data"] = b64encode(a.tobytes())
        elif k.startswith("voxels_"):
            body["voxels"][k[len("voxels_") :]] = encode_array(a)
        elif k.startswith("esdf_points_"):
            body["esdf"].setdefault("points", {})[k[len("esdf_points_") :]] = encode_array(a)
        elif k.startswith(("esdf_", "collision_")):
            section, _, name = k.partition("_")
            body[section][name] = encode_array(a)
        elif k.startswith("depth_"):
            j = int(k.split("_")[1])
            body["depth"][j]["rgb" if k.endswith("_rgb") else "depth"] = encode_array(a)
    if "points_alpha" in arrays:
        body["points"] = {k: encode_array(arrays[f"points_{k}"]) for k in ("alpha", "inside")}
    if "mesh_ply" in arrays:
        ply = arrays["mesh_ply"].tobytes()
        body["mesh"] = {"format": "ply", "data": b64encode(ply), "bytes": len(ply)}
    return httpx.Response(200, json=body, headers=headers)


def error(
    status: int,
    field: str = "views[0].T_world_cam",
    problem: str = "rotation is not orthonormal",
    request_id: str = "rid-err",
    headers: dict | None = None,
) -> httpx.Response:
    return httpx.Response(
        status,
        json={"detail": [{"field": field, "problem": problem}], "request_id": request_id},
        headers={"x-request-id": request_id, **(headers or {})},
    )


class Recorder:
    """A MockTransport handler that records requests and plays a script of responses (callables or Responses;
    exceptions are raised), then falls back to `answer`."""

    def __init__(self, *script):
        self.script = list(script)
        self.requests: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        if self.script:
            item = self.script.pop(0)
            if isinstance(item, Exception):
                raise item
            return item(request) if callable(item) else item
        return answer(request)
