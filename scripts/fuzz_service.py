"""Long fuzzing run of the occupancy service (not a unit test): the hypothesis strategies of tests/fuzzing.py (valid-
looking requests that get past image decoding, graded against the documented limits) and schemathesis with every
check (tests/schemathesis.toml), against a server without an API key and then one with a key, started here one at a
time (`occupancy serve` on a free loopback port, the low limits of the `strict_server` test fixture).

    .venv/bin/python scripts/fuzz_service.py                       # 1,000 hypothesis cases + schemathesis, ~15 min
    .venv/bin/python scripts/fuzz_service.py --cases 200 --schemathesis-examples 50    # a few minutes

Prints, per part: cases, case kinds (transport, npz, what the grades expect), status counts, the slowest answer,
5xx answers (503 apart), hangs (no answer, or one later than request_timeout_s + 2 s) and the problems found
(tests/fuzzing.py `check_answer`); for schemathesis, the generated cases and what the server's log saw while it ran.
Exit status 1 when there is a 5xx other than 503, a hang, a problem or a schemathesis failure.
"""

from __future__ import annotations

import argparse
import os
import secrets
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))
import fuzzing  # noqa: E402

try:  # the test fixture's server process and limits (needs pytest)
    from service_fixtures import STRICT_LIMITS, ServerProcess  # noqa: E402
except ImportError:  # pragma: no cover - a venv without the test extra
    STRICT_LIMITS = {
        "--max-body-bytes": 1024 * 1024,
        "--max-image-pixels": 100_000,
        "--max-voxels": 20_000,
        "--max-points": 1000,
        "--max-depth-pixels": 20_000,
    }
    ServerProcess = None


class _Server:
    """`occupancy serve` in a subprocess (the fallback of tests/service_fixtures.ServerProcess)."""

    def __init__(self, log_dir: Path, args: list[str], env: dict[str, str], name: str):
        import socket

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = log_dir / f"{name}-{self.port}.log"
        self.args = args
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("OCCUPANCY_")} | env

    def start(self) -> _Server:
        cmd = [sys.executable, "-m", "occupancy_cli", "serve", "--port", str(self.port), *self.args]
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(cmd, cwd=REPO, env=self.env, stdout=self._log, stderr=subprocess.STDOUT)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 180:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}; see {self.log_path}")
            try:
                if httpx.get(self.url + "/readyz", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.25)
        self.stop()
        raise RuntimeError(f"server not ready within 180 s; see {self.log_path}")

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._log.close()


class Part:
    """The figures of one part of the run (hypothesis or schemathesis, with or without a key)."""

    def __init__(self, name: str, deadline_s: float):
        self.name = name
        self.deadline_s = deadline_s
        self.cases = 0
        self.kinds: Counter = Counter()
        self.statuses: Counter = Counter()
        self.max_latency_s = 0.0
        self.hangs = 0
        self.problems: list[str] = []
        self.note = ""

    def answer(self, status: int, seconds: float) -> None:
        self.statuses[status] += 1
        self.max_latency_s = max(self.max_latency_s, seconds)
        if status == 0 or seconds > self.deadline_s + fuzzing.SLACK_S:
            self.hangs += 1

    @property
    def server_errors(self) -> int:
        return sum(n for s, n in self.statuses.items() if s >= 500 and s != 503)

    def print(self) -> None:
        statuses = ", ".join(f"{s}: {n}" for s, n in sorted(self.statuses.items()))
        print(f"{self.name}: {self.cases} cases{self.note}")
        if self.kinds:
            print("  case kinds: " + ", ".join(f"{k} {n}" for k, n in sorted(self.kinds.items())))
        print(f"  statuses: {statuses}")
        print(
            f"  max latency {self.max_latency_s:.2f} s (deadline {self.deadline_s:g} s); 5xx other than 503: "
            f"{self.server_errors}; 503: {self.statuses.get(503, 0)}; hangs: {self.hangs}; problems: "
            f"{len(self.problems)}"
        )
        for p in self.problems[:10]:
            print(f"    {p}")


def run_hypothesis(url: str, key: str | None, limits: dict, cases: int, seed: int) -> Part:
    part = Part(f"hypothesis, {'with' if key else 'without'} a key", float(limits["request_timeout_s"]))

    def record(case, answer, problems):
        part.cases += 1
        part.kinds[case.kind] += 1
        part.answer(answer.status, answer.elapsed_s)
        part.problems += [f"{case.kind} {answer.status}: {p}" for p in problems]

    headers = {"Authorization": f"Bearer {key}"} if key else {}
    fuzzing.fuzz(url, headers, limits, cases, seed, record)
    return part


def run_schemathesis(server, key: str | None, deadline_s: float, examples: int, seed: int, out_dir: Path) -> Part:
    part = Part(f"schemathesis, {'with' if key else 'without'} a key", deadline_s)
    seen = len(fuzzing.server_requests(server.log_text()))
    cmd = fuzzing.schemathesis_command(server.url, key, examples, seed, deadline_s)
    proc = subprocess.run(cmd, cwd=out_dir, capture_output=True, text=True, timeout=3600)
    out = proc.stdout + proc.stderr
    (out_dir / f"schemathesis-{'key' if key else 'nokey'}.txt").write_text(out)
    part.cases = fuzzing.schemathesis_generated(out) or 0
    answers = fuzzing.server_requests(server.log_text())[seen:]
    part.note = f" generated, {len(answers)} requests in the server log, schemathesis exit status {proc.returncode}"
    for a in answers:
        part.answer(int(a["status"]), float(a["duration_ms"]) / 1000.0)
    if proc.returncode != 0:
        summary = out[out.rfind("SUMMARY") :] if "SUMMARY" in out else out[-2000:]
        part.problems.append("schemathesis failed:\n" + summary)
    return part


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=1000, help="hypothesis cases in all, half per server")
    ap.add_argument("--schemathesis-examples", type=int, default=300, help="--max-examples per operation and run")
    ap.add_argument("--seed", type=int, default=20240607)
    ap.add_argument("--request-timeout", type=float, default=10.0, help="the servers' request_timeout_s")
    ap.add_argument("--out", type=Path, default=None, help="folder for the server logs and schemathesis output")
    args = ap.parse_args()
    out_dir = args.out or Path(tempfile.mkdtemp(prefix="fuzz-service-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    start = ServerProcess or _Server
    server_args = [a for k, v in STRICT_LIMITS.items() for a in (k, str(v))]
    server_args += ["--request-timeout", str(args.request_timeout)]
    parts: list[Part] = []
    t0 = time.monotonic()
    for key in (None, secrets.token_urlsafe(16)):
        env = {"OCCUPANCY_API_KEY": key} if key else {}
        server = start(out_dir, server_args, env, name="key" if key else "nokey").start()
        try:
            headers = {"Authorization": f"Bearer {key}"} if key else {}
            limits = httpx.get(server.url + "/model", headers=headers, timeout=10).json()["limits"]
            print(f"server {'with' if key else 'without'} a key on {server.url}: limits {limits}", flush=True)
            parts.append(run_hypothesis(server.url, key, limits, args.cases // 2, args.seed + (1 if key else 0)))
            parts[-1].print()
            deadline_s = limits["request_timeout_s"]
            parts.append(run_schemathesis(server, key, deadline_s, args.schemathesis_examples, args.seed, out_dir))
            parts[-1].print()
            sys.stdout.flush()
        finally:
            server.stop()
    total = Part("total", args.request_timeout)
    for p in parts:
        total.cases += p.cases
        total.statuses += p.statuses
        total.max_latency_s = max(total.max_latency_s, p.max_latency_s)
        total.hangs += p.hangs
        total.problems += p.problems
    total.note = f" in {time.monotonic() - t0:.0f} s; logs and schemathesis output in {out_dir}"
    print()
    total.print()
    return 1 if total.server_errors or total.hangs or total.problems else 0


if __name__ == "__main__":
    sys.exit(main())
