"""Load test of the occupancy service on loopback, good and hostile requests mixed (not a unit test).

For each client count of `--clients` (default 4) the clients share one plan of `--requests` requests, a fraction
`--hostile` of them drawn from the hostile corpus of tests/request_builders.py (the one tests/test_service_hostile.py
sends), the rest the good request; each client sends its next request as soon as it has an answer and waits
Retry-After after a 503. A level ends when its plan is done or after `--duration` seconds (requests in flight then
still get their answer, within the server's deadline + 1 s or they count as hung).

Checks (exit status 1 when one fails): every answer is 200, a 4xx or a 503 with Retry-After (never another 5xx, a
dropped connection or silence); every answer comes within the server's request deadline + 1 s; a hostile case
gets its corpus status (or 503 + Retry-After); a good request gets 200 or 503. Reports the good requests' p50/p99
latency (their 200s), the throughput, the status counts and the server's resident memory (VmRSS) at the start,
its peak (sampled every 0.1 s) and at the end.

    .venv/bin/python scripts/load_test.py --start-server --concurrency 1 --queue 2 --request-timeout 5
    .venv/bin/python scripts/load_test.py --url http://127.0.0.1:8000 --pid 1234 --api-key KEY
    .venv/bin/python scripts/load_test.py --hostile 0 --clients 1 4 --duration 20    # good traffic only

Without `--url` the script starts `occupancy serve` itself on a free loopback port, with a fresh API key (so the
wrong-key cases get 401) and its log in a temporary file, scanned afterwards for 5xx answers other than 503. With
`--url` (127.0.0.1 / localhost only) the auth cases are sent only when `--api-key` is given. Corpus cases whose
status follows from the corpus server's low limits (LIMIT_DEPENDENT) are left out: elsewhere they may be a 200.

The good request (`--request standard`): 3 views at 384x216 (eye_left of the first eval scene of data/sim at head
poses 0, 7, 14 when present, else synthetic images), the full workspace at 1 cm as state+alpha+visibility, one
320x240 depth map and 10k query points. `--request small`: 1 view, native-resolution state grid.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import numpy as np

from occupancy.camera import intrinsics_from_fov
from occupancy_client.protocol import SceneFile, b64encode, encode_array, look_at

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))
from request_builders import AUTH_CASES, CASES, LIMIT_DEPENDENT, send  # noqa: E402

LATE_SLACK_S = 1.0  # an answer later than the server's deadline + this is a hang
# sent first (in a shuffled order), then the rest of the corpus, round and round
PRIORITY_CASES = (
    "src_fx_1e-30",
    "src_cx_1e200",
    "depth_fx_1e-30",
    "depth_cx_1e200_outside",
    "depth_cx_cy_1e200_in_box",
    "src_pose_1e150",
    "depth_pose_1e150",
    "voxels_1e9",
    "voxels_subbox_1e9",
    "image_jpeg_scan_bomb",
    "slow_body",
    "content_length_over_limit",
    "chunked_over_limit",
    "method_FOO",
    "method_BAR_healthz",
    "wrong_key",
)


# ---------------------------------------------------------------- the good request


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
        scene = SceneFile.read(data / (split.get("eval") or split["train"])[0])

        def camera(name: str) -> dict:
            c = scene.entry(name)
            return {"K": c.K.tolist(), "width": c.width, "height": c.height, "T_world_cam": c.T_world_cam.tolist()}

        views = [
            {"image": b64encode((scene.root / "rgb" / f"{name}.png").read_bytes()), **camera(name)}
            for name in (scene.find("eye_left", hp)[0] for hp in (0, 7, 14))
        ]
        depth = camera(scene.find("head_rgbd")[0])
        root = scene.root
        return views, depth, f"data/sim/{root.name}"
    except Exception:  # noqa: BLE001 - no dataset: synthetic images
        rng = np.random.default_rng(0)
        views = []
        for eye in ((-0.6, -0.2, 0.6), (-0.6, 0.0, 0.6), (-0.6, 0.2, 0.6)):
            png = _png(rng.integers(0, 256, (216, 384, 3), dtype=np.uint8))
            views.append({"image": b64encode(png), **_cam(384, 216, eye)})
        return views, _cam(320, 240, (-0.5, 0.0, 0.7)), "synthetic"


def build_request(kind: str) -> tuple[dict, str]:
    views, depth, source = standard_views()
    if kind == "small":
        return {"views": views[:1]}, source
    pts = np.random.default_rng(1).uniform([-0.3, -0.4, 0.0], [0.3, 0.4, 0.3], (10_000, 3)).astype(np.float32)
    outputs = {
        "voxels": {"voxel_size": 0.01, "encoding": ["state_u8", "alpha_f16", "visibility_u8"]},
        "depth": [depth],
        "points": encode_array(pts),
    }
    return {"views": views, "outputs": outputs}, source


# ---------------------------------------------------------------- the server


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


class RssSampler:
    """VmRSS of `pid` every `period` s in a thread; `peak` in MB (None without a pid)."""

    def __init__(self, pid: int | None, period: float = 0.1):
        self.pid, self.period = pid, period
        self.peak: float | None = rss_mb(pid)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            now = rss_mb(self.pid)
            if now is not None:
                self.peak = max(self.peak or 0.0, now)

    def __enter__(self) -> RssSampler:
        if self.pid:
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()


def check_loopback(url: str) -> None:
    host = urlsplit(url).hostname
    if host not in ("127.0.0.1", "localhost", "::1"):
        sys.exit(f"load_test: only a server on 127.0.0.1 is a target, not {host!r}")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(serve_args: list[str], api_key: str | None, log_path: Path, timeout: float = 300):
    """`occupancy serve` on a free loopback port (OCCUPANCY_* of this environment dropped); (process, url) once
    /readyz answers 200. Its stdout and stderr go to `log_path`."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("OCCUPANCY_")}
    if api_key:
        env["OCCUPANCY_API_KEY"] = api_key
    cmd = [sys.executable, "-m", "occupancy_cli", "serve", "--host", "127.0.0.1", "--port", str(port), *serve_args]
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            sys.exit(f"server exited during start-up ({proc.returncode}):\n{log_path.read_text()[-3000:]}")
        time.sleep(0.25)
    stop_server(proc)
    sys.exit(f"server not ready within {timeout} s:\n{log_path.read_text()[-3000:]}")


def stop_server(proc: subprocess.Popen, timeout: float = 60) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def server_info(url: str, api_key: str | None) -> dict:
    headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
    r = httpx.get(url + "/model", headers=headers, timeout=30)
    r.raise_for_status()
    return r.json()


def server_errors(log_text: str) -> list[str]:
    """Access-log lines of answers with a 5xx other than 503, and logged tracebacks."""
    bad = []
    for line in log_text.splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            if "Traceback" in line:
                bad.append(line)
            continue
        status = rec.get("status") if isinstance(rec, dict) else None
        if (isinstance(status, int) and status >= 500 and status != 503) or (
            isinstance(rec, dict) and rec.get("message") in ("unhandled error", "inference failed")
        ):
            bad.append(line)
    return bad


def warm_up(url: str, body: bytes, headers: dict, deadline_s: float, n: int = 3, tries: int = 20) -> None:
    """`n` good requests answered 200 (caches and the allocator settle before the start RSS); a 503 (a busy
    machine: past the deadline) is retried after Retry-After, up to `tries` requests in all."""
    ok = 0
    for _ in range(tries):
        r = httpx.post(url + "/occupancy", content=body, headers=headers, timeout=deadline_s + 30)
        if r.status_code == 200:
            ok += 1
            if ok == n:
                return
        elif r.status_code == 503:
            time.sleep(float(r.headers.get("retry-after", 1)))
        else:
            r.raise_for_status()
    sys.exit(f"load_test: the good request got {ok} 200s in {tries} tries (last {r.status_code}: {r.text[:300]})")


# ---------------------------------------------------------------- the mixed run


def hostile_pool(with_auth: bool) -> list[tuple[str, object, int]]:
    """(id, request, expected status) of the corpus cases that hold against any server (with_auth: one with a key)."""
    return [
        (name, request, status)
        for name, request, status, _ in CASES
        if name not in LIMIT_DEPENDENT and (with_auth or name not in AUTH_CASES)
    ]


def make_plan(n: int, hostile_fraction: float, pool: list, seed: int) -> list:
    """`n` entries, None for the good request and (id, request, expected) for a hostile one; round(n * fraction)
    hostile ones at shuffled positions, PRIORITY_CASES first (shuffled), then the rest of `pool`, round and round."""
    rng = random.Random(seed)
    n_hostile = round(n * hostile_fraction) if pool else 0
    first = [c for c in pool if c[0] in PRIORITY_CASES]
    rest = [c for c in pool if c[0] not in PRIORITY_CASES]
    rng.shuffle(first)
    rng.shuffle(rest)
    order = first + rest
    hostile = [order[i % len(order)] for i in range(n_hostile)] if order else []
    slots = sorted(rng.sample(range(n), n_hostile))
    plan: list = [None] * n
    for slot, case in zip(slots, hostile, strict=True):
        plan[slot] = case
    return plan


def _problem(payload) -> str:
    """What a 503 says, without its numbers: "at capacity", "past the deadline (at queue)", "not ready", ..."""
    try:
        text = (json.loads(payload) if isinstance(payload, str) else payload)["detail"][0]["problem"]
    except (ValueError, KeyError, IndexError, TypeError):
        return "unparsed"
    if text.startswith("at capacity"):
        return "at capacity"
    if "deadline" in text:
        stage = re.search(r"\(at (\w+)\)", text)
        return f"past the deadline (at {stage.group(1) if stage else '?'})"
    return re.sub(r"[0-9.]+", "N", text.split(";")[0])


def _pct(a: list[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(a), q)) if a else None


def run_mixed(
    url: str,
    good_body: bytes,
    *,
    pid: int | None = None,
    api_key: str | None = None,
    with_auth: bool | None = None,
    clients: int = 4,
    requests: int = 450,
    hostile_fraction: float = 0.3,
    max_seconds: float = 300.0,
    seed: int = 0,
    deadline_s: float | None = None,
    max_body: int | None = None,
) -> dict:
    """One level: `clients` threads work through one plan (make_plan) against `url` until it is done or
    `max_seconds` have passed. Returns the figures and the failed checks (`violations`: answers that break the
    200 / 4xx / 503-with-Retry-After rule, dropped or hung ones and late ones; `mismatches`: hostile cases answered
    other than their corpus status or 503, good requests answered other than 200 or 503)."""
    check_loopback(url)
    if deadline_s is None or max_body is None:
        limits = server_info(url, api_key)["limits"]
        deadline_s = limits["request_timeout_s"] if deadline_s is None else deadline_s
        max_body = limits["max_body_bytes"] if max_body is None else max_body
    with_auth = bool(api_key) if with_auth is None else with_auth
    plan = make_plan(requests, hostile_fraction, hostile_pool(with_auth), seed)
    late_after = deadline_s + LATE_SLACK_S
    client_timeout = deadline_s + 10.0
    good_headers = {"Content-Type": "application/json"}
    if api_key:
        good_headers["Authorization"] = f"Bearer {api_key}"

    lock = threading.Lock()
    cursor = iter(plan)
    records: list[dict] = []  # kind, case, status, seconds, retry_after, problem
    t_start = time.monotonic()
    t_end = t_start + max_seconds

    def next_entry():
        with lock:
            if time.monotonic() >= t_end:
                return StopIteration
            return next(cursor, StopIteration)

    def one(c: httpx.Client, entry) -> dict:
        t0 = time.monotonic()
        rec = {"kind": "good" if entry is None else "hostile", "case": None if entry is None else entry[0]}
        try:
            if entry is None:
                r = c.post(url + "/occupancy", content=good_body, headers=good_headers, timeout=client_timeout)
                status, headers = r.status_code, r.headers
                detail = "" if status == 200 else r.text[:300]
                problem = _problem(r.text) if status == 503 else None
            else:
                status, headers, payload = send(
                    url, entry[1], api_key=api_key, timeout=client_timeout, max_body=max_body, client=c
                )
                detail = json.dumps(payload)[:300]
                problem = _problem(payload) if status == 503 else None
        except (httpx.TimeoutException, TimeoutError):
            rec.update(status=None, seconds=time.monotonic() - t0, problem=f"no answer within {client_timeout} s")
            return rec
        except (httpx.HTTPError, OSError, ValueError, IndexError) as e:
            rec.update(status=None, seconds=time.monotonic() - t0, problem=f"{type(e).__name__}: {e}")
            return rec
        rec.update(status=status, seconds=time.monotonic() - t0, retry_after=headers.get("retry-after"), detail=detail)
        if problem:
            rec["why_503"] = problem
        return rec

    def client_loop():
        with httpx.Client() as c:
            while True:
                entry = next_entry()
                if entry is StopIteration:
                    return
                rec = one(c, entry)
                rec["expected"] = None if entry is None else entry[2]
                with lock:
                    records.append(rec)
                if rec["status"] == 503:
                    try:
                        wait = float(rec.get("retry_after") or 1)
                    except ValueError:
                        wait = 1.0
                    time.sleep(max(min(wait, t_end - time.monotonic()), 0.0))

    rss_start = rss_mb(pid)
    with RssSampler(pid) as sampler:
        threads = [threading.Thread(target=client_loop, daemon=True) for _ in range(clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(max_seconds + client_timeout + 60)
        wall = time.monotonic() - t_start
    time.sleep(0.5)  # the server frees what its last answers held
    rss_end = rss_mb(pid)

    violations, mismatches = [], []
    stuck = sum(t.is_alive() for t in threads)
    if stuck:
        violations.append(f"{stuck} clients still waiting for an answer {max_seconds + client_timeout + 60:.0f} s on")
    for rec in records:
        name = rec["case"] or "good"
        status, seconds = rec["status"], rec["seconds"]
        if status is None:
            violations.append(f"{name}: {rec['problem']} (after {seconds:.2f} s)")
            continue
        if not (status == 200 or 400 <= status < 500 or (status == 503 and rec.get("retry_after"))):
            violations.append(f"{name}: {status} (retry-after {rec.get('retry_after')!r}) {rec.get('detail', '')}")
        if seconds > late_after:
            violations.append(f"{name}: {status} after {seconds:.2f} s (deadline {deadline_s} s + {LATE_SLACK_S} s)")
        allowed = {200, 503} if rec["kind"] == "good" else {rec["expected"], 503}
        if status not in allowed:
            mismatches.append(f"{name}: {status} (expected {sorted(allowed)}) {rec.get('detail', '')}")

    good = [r for r in records if r["kind"] == "good"]
    hostile = [r for r in records if r["kind"] == "hostile"]
    lat_ms = [1000.0 * r["seconds"] for r in good if r["status"] == 200]
    slowest = max(records, key=lambda r: r["seconds"], default=None)
    return {
        "clients": clients,
        "planned": len(plan),
        "sent": len(records),
        "good_sent": len(good),
        "hostile_sent": len(hostile),
        "hostile_cases": len({r["case"] for r in hostile}),
        "wall_s": wall,
        "answers_per_s": len(records) / wall if wall > 0 else None,
        "good_ok_per_s": len(lat_ms) / wall if wall > 0 else None,
        "good_p50_ms": _pct(lat_ms, 50),
        "good_p99_ms": _pct(lat_ms, 99),
        "good_max_ms": max(lat_ms, default=None),
        "good_status": dict(sorted(Counter(str(r["status"]) for r in good).items())),
        "hostile_status": dict(sorted(Counter(str(r["status"]) for r in hostile).items())),
        "why_503": dict(Counter(r["why_503"] for r in records if r.get("why_503")).most_common()),
        "hostile_by_case": {
            c: dict(Counter(str(r["status"]) for r in hostile if r["case"] == c))
            for c in sorted({r["case"] for r in hostile})
        },
        "slowest_s": slowest["seconds"] if slowest else None,
        "slowest_what": (slowest["case"] or "good") if slowest else None,
        "deadline_s": deadline_s,
        "late_after_s": late_after,
        "rss_start_mb": rss_start,
        "rss_peak_mb": sampler.peak,
        "rss_end_mb": rss_end,
        "violations": violations,
        "mismatches": mismatches,
    }


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.0f} ms"


def report(res: dict) -> str:
    lines = [
        f"clients {res['clients']}: {res['sent']} of {res['planned']} planned requests ({res['good_sent']} good, "
        f"{res['hostile_sent']} hostile of {res['hostile_cases']} corpus cases) in {res['wall_s']:.1f} s: "
        f"{res['answers_per_s']:.2f} answers/s, {res['good_ok_per_s']:.2f} good 200s/s",
        f"  good latency (200s): p50 {_ms(res['good_p50_ms'])}, p99 {_ms(res['good_p99_ms'])}, "
        f"max {_ms(res['good_max_ms'])}",
        f"  status counts: good {res['good_status']}; hostile {res['hostile_status']}; 503s: {res['why_503']}",
        f"  slowest answer {res['slowest_s']:.2f} s ({res['slowest_what']}); hung = later than "
        f"{res['late_after_s']:.1f} s (deadline {res['deadline_s']} s + {LATE_SLACK_S} s)",
    ]
    if res["rss_start_mb"] and res["rss_end_mb"]:
        s, p, e = res["rss_start_mb"], res["rss_peak_mb"], res["rss_end_mb"]
        lines.append(
            f"  server RSS: start {s:.0f} MB, peak {p:.0f} MB, end {e:.0f} MB (drift {e - s:+.0f} MB, "
            f"{100 * (e - s) / s:+.1f} %)"
        )
    else:
        lines.append("  server RSS: n/a (no --pid)")
    ok = not res["violations"]
    lines.append(f"  only 200 / 4xx / 503 with Retry-After, none hung: {'yes' if ok else 'NO'}")
    lines += [f"    {v}" for v in res["violations"][:20]]
    lines.append(
        f"  hostile cases got their corpus status (or 503), good ones 200 or 503: "
        f"{'yes' if not res['mismatches'] else 'NO'}"
    )
    lines += [f"    {m}" for m in res["mismatches"][:20]]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    target = p.add_mutually_exclusive_group()
    target.add_argument("--url", default=None, help="an already running server on 127.0.0.1")
    target.add_argument("--start-server", action="store_true", help="start `occupancy serve` (the default)")
    p.add_argument("--pid", type=int, default=None, help="with --url: the server's process id, for its RSS")
    p.add_argument("--api-key", default=os.environ.get("OCCUPANCY_API_KEY"), help="default: OCCUPANCY_API_KEY")
    p.add_argument("--concurrency", type=int, default=None, help="with --start-server: `occupancy serve` flag")
    p.add_argument("--queue", type=int, default=None, help="with --start-server: `occupancy serve` flag")
    p.add_argument("--request-timeout", type=float, default=None, help="with --start-server: `occupancy serve` flag")
    p.add_argument("--clients", type=int, nargs="+", default=[4], help="client counts, one level each")
    p.add_argument("--requests", type=int, default=450, help="requests per level (default 450)")
    p.add_argument("--hostile", type=float, default=0.3, help="fraction of hostile requests (default 0.3)")
    p.add_argument("--duration", type=float, default=300.0, help="at most this many seconds per level")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--request", choices=["standard", "small"], default="standard", help="the good request")
    p.add_argument("--server-log", default=None, help="with --start-server: the server's log file (default: temp)")
    p.add_argument("--json", default=None, help="also write the results here")
    p.add_argument("--server-args", nargs=argparse.REMAINDER, default=[], help="more `occupancy serve` flags")
    args = p.parse_args()
    if not 0 <= args.hostile <= 1:
        p.error("--hostile is a fraction in [0, 1]")

    proc = log_path = None
    url, pid, api_key = args.url, args.pid, args.api_key
    if url is None:
        serve_args = list(args.server_args)
        for flag, value in (
            ("--concurrency", args.concurrency),
            ("--queue", args.queue),
            ("--request-timeout", args.request_timeout),
        ):
            if value is not None:
                serve_args += [flag, str(value)]
        api_key = api_key or secrets.token_hex(16)
        if args.server_log:
            log_path = Path(args.server_log)
        else:
            fd, name = tempfile.mkstemp(prefix="occupancy-load-", suffix=".log")
            os.close(fd)
            log_path = Path(name)
        proc, url = start_server(serve_args, api_key, log_path)
        pid = proc.pid
    check_loopback(url)
    try:
        info = server_info(url, api_key)
        limits = info["limits"]
        req, source = build_request(args.request)
        body = json.dumps(req).encode()
        headers = {"Content-Type": "application/json", **({"Authorization": f"Bearer {api_key}"} if api_key else {})}
        warm_up(url, body, headers, limits["request_timeout_s"])
        pool = hostile_pool(bool(api_key))
        print(
            f"server {url}{f' (started here, pid {pid}, log {log_path})' if proc else ''}: concurrency "
            f"{limits['concurrency']}, queue {limits['queue']}, request deadline {limits['request_timeout_s']} s, "
            f"body limit {limits['max_body_bytes']} B, threads {info['threads']}, precision {info['precision']}"
        )
        print(
            f"good request {args.request} ({source}, {len(body) / 1e6:.2f} MB); hostile {args.hostile:.0%} from "
            f"{len(pool)} corpus cases ({'auth cases included' if api_key else 'no API key: auth cases left out'})"
        )
        results = []
        rss0 = rss_mb(pid)
        for n in args.clients:
            res = run_mixed(
                url,
                body,
                pid=pid,
                api_key=api_key,
                clients=n,
                requests=args.requests,
                hostile_fraction=args.hostile,
                max_seconds=args.duration,
                seed=args.seed,
                deadline_s=limits["request_timeout_s"],
                max_body=limits["max_body_bytes"],
            )
            results.append(res)
            print(report(res), flush=True)
        rss1 = rss_mb(pid)
        if rss0 and rss1:
            print(f"RSS over the whole run: {rss0:.0f} MB -> {rss1:.0f} MB ({rss1 - rss0:+.0f} MB)")
        alive = httpx.get(url + "/readyz", timeout=10).status_code
        print(f"/readyz after the run: {alive}")
    finally:
        if proc is not None:
            stop_server(proc)
    errors = server_errors(log_path.read_text(errors="replace")) if log_path else []
    if log_path:
        print(f"server log: {len(errors)} lines with a 5xx other than 503 or a traceback")
        for line in errors[:20]:
            print(f"    {line[:400]}")
        if not errors and not args.server_log:
            log_path.unlink()
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {"request": args.request, "source": source, "levels": results, "server_errors": errors}, indent=2
            )
        )
    failed = errors or alive != 200 or any(r["violations"] or r["mismatches"] for r in results)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
