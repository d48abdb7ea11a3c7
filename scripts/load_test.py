"""Load test of the occupancy service on loopback (not a unit test).

For each client count (default 1, 2, 4, 8, 16) every client sends the same request back to back for `--duration`
seconds; a 503 is counted and the client waits Retry-After. Reports throughput of 200s, p50/p95 latency of 200s,
the 503 share and the server's RSS before/after each level (drift).

    .venv/bin/python scripts/load_test.py                       # starts `occupancy serve` itself
    .venv/bin/python scripts/load_test.py --url http://127.0.0.1:8000 --pid 1234
    .venv/bin/python scripts/load_test.py --request small --duration 10 --clients 1 4

The standard request: 3 views at 384x216 (eye_left of the first eval scene of data/sim at head poses 0, 7, 14 when
present, else synthetic images), the full workspace at 1 cm as state+alpha+visibility, one 320x240 depth map and
10k query points. `--request small`: 1 view, native-resolution state grid.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

from occupancy.camera import intrinsics_from_fov, look_at

REPO = Path(__file__).resolve().parent.parent


def _cam(w, h, eye):
    K = intrinsics_from_fov(w, h, 60.0, w / 2, h / 2)
    T = look_at(np.asarray(eye, float), np.array([0.0, 0.0, 0.1]))
    return {"K": K.tolist(), "width": w, "height": h, "T_world_cam": T.tolist()}


def _png(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", rgb[..., ::-1])
    return buf.tobytes()


def standard_views() -> tuple[list[dict], dict, str]:
    data = REPO / "data" / "sim"
    try:
        from occupancy.data import load_split

        split = load_split(data)
        root = data / (split.get("eval") or split["train"])[0]
        meta = json.loads((root / "cameras.json").read_text())
        cams = {c["name"]: c for c in meta["cameras"]}
        views = []
        for hp in (0, 7, 14):
            c = next(c for c in meta["cameras"] if c["role"] == "eye_left" and c.get("head_pose") == hp)
            png = (root / "rgb" / f"{c['name']}.png").read_bytes()
            views.append(
                {
                    "image": base64.b64encode(png).decode(),
                    "K": c["K"],
                    "width": c["width"],
                    "height": c["height"],
                    "T_world_cam": c["T_world_cam"],
                }
            )
        head = next(c for c in cams.values() if c["role"] == "head_rgbd")
        depth = {"K": head["K"], "width": head["width"], "height": head["height"], "T_world_cam": head["T_world_cam"]}
        return views, depth, f"data/sim/{root.name}"
    except Exception:  # noqa: BLE001 - no dataset: synthetic images
        rng = np.random.default_rng(0)
        views = []
        for eye in ((-0.6, -0.2, 0.6), (-0.6, 0.0, 0.6), (-0.6, 0.2, 0.6)):
            png = _png(rng.integers(0, 256, (216, 384, 3), dtype=np.uint8))
            views.append({"image": base64.b64encode(png).decode(), **_cam(384, 216, eye)})
        return views, _cam(320, 240, (-0.5, 0.0, 0.7)), "synthetic"


def build_request(kind: str) -> tuple[dict, str]:
    views, depth, source = standard_views()
    if kind == "small":
        return {"views": views[:1]}, source
    pts = np.random.default_rng(1).uniform([-0.3, -0.4, 0.0], [0.3, 0.4, 0.3], (10_000, 3)).astype(np.float32)
    outputs = {
        "voxels": {"voxel_size": 0.01, "encoding": ["state_u8", "alpha_f16", "visibility_u8"]},
        "depth": [depth],
        "points": {"dtype": "float32", "shape": [10_000, 3], "data": base64.b64encode(pts.tobytes()).decode()},
    }
    return {"views": views, "outputs": outputs}, source


def rss_mb(pid: int | None) -> float | None:
    if not pid:
        return None
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


async def level(url: str, body: bytes, headers: dict, clients: int, duration: float) -> dict:
    lat: list[float] = []
    counts = {"200": 0, "503": 0, "other": 0}
    deadline = time.perf_counter() + duration

    async def client(c: httpx.AsyncClient):
        while time.perf_counter() < deadline:
            t0 = time.perf_counter()
            r = await c.post(url + "/occupancy", content=body, headers=headers)
            dt = time.perf_counter() - t0
            if r.status_code == 200:
                counts["200"] += 1
                lat.append(dt)
            elif r.status_code == 503:
                counts["503"] += 1
                await asyncio.sleep(min(float(r.headers.get("retry-after", 1)), max(deadline - time.perf_counter(), 0)))
            else:
                counts["other"] += 1

    t0 = time.perf_counter()
    limits = httpx.Limits(max_connections=clients + 2)
    async with httpx.AsyncClient(timeout=600, limits=limits) as c:
        await asyncio.gather(*(client(c) for _ in range(clients)))
    wall = time.perf_counter() - t0
    a = np.asarray(lat) * 1000
    return {
        "clients": clients,
        "ok": counts["200"],
        "rejected_503": counts["503"],
        "other": counts["other"],
        "throughput_rps": counts["200"] / wall,
        "p50_ms": float(np.percentile(a, 50)) if len(a) else None,
        "p95_ms": float(np.percentile(a, 95)) if len(a) else None,
        "wall_s": wall,
    }


def start_server(args) -> tuple[subprocess.Popen, str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {k: v for k, v in os.environ.items() if not k.startswith("OCCUPANCY_")}
    cmd = [sys.executable, "-m", "occupancy.cli", "serve", "--port", str(port), *args.server_args]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    for _ in range(600):
        try:
            if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            sys.exit("server exited during start-up")
        time.sleep(0.5)
    proc.kill()
    sys.exit("server not ready")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--url", default=None, help="an already running server (default: start one)")
    p.add_argument("--pid", type=int, default=None, help="its process id, for RSS")
    p.add_argument("--api-key", default=os.environ.get("OCCUPANCY_API_KEY"))
    p.add_argument("--clients", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    p.add_argument("--duration", type=float, default=30.0, help="seconds per client count")
    p.add_argument("--request", choices=["standard", "small"], default="standard")
    p.add_argument("--server-args", nargs=argparse.REMAINDER, default=[], help="extra `occupancy serve` flags")
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args()

    proc = None
    url, pid = args.url, args.pid
    if url is None:
        proc, url = start_server(args)
        pid = proc.pid
    headers = {"Content-Type": "application/json"}
    if args.api_key:
        headers["Authorization"] = f"Bearer {args.api_key}"
    info = httpx.get(url + "/model", headers=headers, timeout=30).json()
    req, source = build_request(args.request)
    body = json.dumps(req).encode()
    print(
        f"server {url}: concurrency {info['limits']['concurrency']}, queue {info['limits']['queue']}, "
        f"threads {info['threads']}, precision {info['precision']}; request {args.request} ({source}, "
        f"{len(body) / 1e6:.2f} MB)"
    )
    r = httpx.post(url + "/occupancy", content=body, headers=headers, timeout=600)  # warm caches
    r.raise_for_status()
    results = []
    rss0 = rss_mb(pid)
    try:
        print(f"{'clients':>7} {'ok':>5} {'503':>5} {'req/s':>7} {'p50 ms':>8} {'p95 ms':>8} {'RSS MB':>15}")
        for n in args.clients:
            before = rss_mb(pid)
            res = asyncio.run(level(url, body, headers, n, args.duration))
            res["rss_before_mb"], res["rss_after_mb"] = before, rss_mb(pid)
            results.append(res)
            rss = f"{before:.0f}->{res['rss_after_mb']:.0f}" if before else "n/a"
            p50 = f"{res['p50_ms']:.0f}" if res["p50_ms"] is not None else "-"
            p95 = f"{res['p95_ms']:.0f}" if res["p95_ms"] is not None else "-"
            print(
                f"{n:>7} {res['ok']:>5} {res['rejected_503']:>5} {res['throughput_rps']:>7.2f} {p50:>8} {p95:>8} "
                f"{rss:>15}"
            )
        rss1 = rss_mb(pid)
        if rss0 and rss1:
            print(f"RSS drift over the run: {rss0:.0f} MB -> {rss1:.0f} MB ({rss1 - rss0:+.0f} MB)")
        if args.json:
            Path(args.json).write_text(
                json.dumps(
                    {
                        "request": args.request,
                        "source": source,
                        "levels": results,
                        "rss_start_mb": rss0,
                        "rss_end_mb": rss1,
                    },
                    indent=2,
                )
            )
    finally:
        if proc is not None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(60)


if __name__ == "__main__":
    main()
