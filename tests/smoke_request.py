"""Container smoke check: POST one real /occupancy request to $SMOKE_URL and check the answer.

Needs only the Python client (occupancy_client: httpx and numpy; the PNG is written with zlib). Exit 0 on success;
run by .ci/run through container-smoke, or by hand: SMOKE_URL=http://127.0.0.1:8000 python tests/smoke_request.py
"""

from __future__ import annotations

import os
import sys
import time

import httpx
import numpy as np

from occupancy_client.encoding import encode_png
from occupancy_client.protocol import b64encode, decode_array, look_at


def camera(w: int, h: int, eye) -> dict:
    f = 0.5 * w / np.tan(np.deg2rad(30))
    return {
        "K": [[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]],
        "width": w,
        "height": h,
        "T_world_cam": look_at(eye, (0.0, 0.0, 0.1)).tolist(),
    }


def main() -> int:
    url = os.environ.get("SMOKE_URL", "http://127.0.0.1:8000").rstrip("/")
    headers = {"Authorization": f"Bearer {os.environ['SMOKE_API_KEY']}"} if os.environ.get("SMOKE_API_KEY") else {}
    started = time.monotonic()
    deadline = started + float(os.environ.get("SMOKE_READY_TIMEOUT", "180"))
    while True:  # /healthz answers before the model is loaded; wait for readiness
        try:
            if httpx.get(url + "/readyz", timeout=5).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            print("smoke: server never became ready", file=sys.stderr)
            return 1
        time.sleep(0.2)
    ready_s = time.monotonic() - started
    info = httpx.get(url + "/model", headers=headers, timeout=30).json()
    rng = np.random.default_rng(0)
    w, h = 128, 72
    views = []
    for eye in ((-0.7, 0.0, 0.55), (-0.6, 0.3, 0.55)):
        image = b64encode(encode_png(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)))
        views.append({"image": image, **camera(w, h, eye)})
    points = rng.uniform(info["workspace"]["bounds_min"], info["workspace"]["bounds_max"], (100, 3))
    body = {
        "views": views,
        "frame_id": "world",
        "outputs": {
            "voxels": {"voxel_size": 0.02, "encoding": ["state_u8", "alpha_f16"]},
            "depth": [camera(64, 48, (-0.7, 0.0, 0.55))],
            "points": points.tolist(),
        },
    }
    t0 = time.perf_counter()
    r = httpx.post(url + "/occupancy", json=body, headers={**headers, "X-Request-ID": "smoke-1"}, timeout=300)
    ms = 1000 * (time.perf_counter() - t0)
    if r.status_code != 200:
        print(f"smoke: /occupancy answered {r.status_code}: {r.text[:500]}", file=sys.stderr)
        return 1
    j = r.json()
    grid = j["voxels"]["grid"]
    alpha = decode_array(j["voxels"]["alpha"])
    extent = np.asarray(info["workspace"]["bounds_max"]) - np.asarray(info["workspace"]["bounds_min"])
    checks = {
        "request id echoed": j["request_id"] == "smoke-1" == r.headers.get("x-request-id"),
        "grid origin": np.allclose(grid["origin"], info["workspace"]["bounds_min"]),
        "grid shape": grid["shape"] == [int(round(e / 0.02)) for e in extent],
        "state array": decode_array(j["voxels"]["state"]).shape == tuple(grid["shape"]),
        "state values": set(np.unique(decode_array(j["voxels"]["state"])).tolist()) <= {0, 1, 255},
        "alpha range": bool(np.all((alpha >= 0) & (alpha <= 1))),
        "depth map": decode_array(j["depth"][0]["depth"]).shape == (48, 64),
        "points": decode_array(j["points"]["alpha"]).shape == (100,),
        "camera echo": np.allclose(j["cameras"][1]["center_world"], (-0.6, 0.3, 0.55)),
        "timing": j["timing_ms"]["total"] > 0,
    }
    bad = httpx.post(url + "/occupancy", json={"views": []}, headers=headers, timeout=30)
    checks["422 names the field"] = bad.status_code == 422 and bad.json()["detail"][0]["field"] == "views"
    failed = [k for k, ok in checks.items() if not ok]
    if failed:
        print(f"smoke: failed checks: {failed}", file=sys.stderr)
        return 1
    timing = f"ready {ready_s:.1f} s after the check started; {ms:.0f} ms for 2 views"
    print(f"smoke: ok ({timing}, grid {grid['shape']}, model {j['model']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
