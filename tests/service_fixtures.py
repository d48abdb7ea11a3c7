"""Fixtures that run the HTTP service as a real subprocess (`python -m occupancy_cli serve`) on a free loopback port.

Loaded from tests/conftest.py via `pytest_plugins`. Servers start lazily, on the first test that asks for them.
The request helpers (png_bytes, synthetic_view, json_view) live in tests/request_builders.py, re-exported here.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from request_builders import json_view, png_bytes, synthetic_view  # noqa: F401 - re-exported for the tests

REPO = Path(__file__).resolve().parent.parent
MODEL_DIR = REPO / "occupancy" / "models" / "default"
TEST_API_KEY = "test-key-0123456789"
START_TIMEOUT_S = float(os.environ.get("TEST_SERVER_START_TIMEOUT_S", "180"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("OCCUPANCY_")}
    env.update(extra)
    return env


class ServerProcess:
    """`occupancy serve` in a subprocess; `url` once ready; JSON-lines log in `log_path`."""

    def __init__(self, log_dir: Path, args: list[str], env: dict[str, str] | None = None, name: str = "server"):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = log_dir / f"{name}-{self.port}.log"
        self.args = args
        self.env = clean_env(**(env or {}))
        self.proc: subprocess.Popen | None = None

    def start(self, wait: bool = True) -> ServerProcess:
        cmd = [sys.executable, "-m", "occupancy_cli", "serve", "--port", str(self.port), *self.args]
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(cmd, cwd=REPO, env=self.env, stdout=self._log, stderr=subprocess.STDOUT)
        if wait:
            self.wait_ready()
        return self

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_ready(self, timeout: float = START_TIMEOUT_S) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log_text()[-3000:]}")
            try:
                if httpx.get(self.url + "/readyz", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.25)
        self.stop()
        raise RuntimeError(f"server not ready within {timeout}s:\n{self.log_text()[-3000:]}")

    def stop(self, timeout: float = 30) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


@pytest.fixture(scope="session")
def service_logs(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("service-logs")


@pytest.fixture(scope="session")
def service_server(service_logs):
    """Default limits (8 MiB body), no key, a deadline that a loaded test machine cannot reach: the end-to-end
    tests (the deadline's own tests start servers with short ones)."""
    args = ["--max-body-bytes", str(8 * 1024 * 1024), "--request-timeout", str(TEST_REQUEST_TIMEOUT_S)]
    server = ServerProcess(service_logs, args, name="main").start()
    yield server
    server.stop()


@pytest.fixture(scope="session")
def service_url(service_server) -> str:
    return service_server.url


STRICT_LIMITS = {
    "--max-body-bytes": 1024 * 1024,
    "--max-image-pixels": 100_000,
    "--max-voxels": 20_000,
    "--max-points": 1000,
    "--max-depth-pixels": 20_000,
    "--max-spheres": 100,
    "--request-timeout": 30,
}
TEST_REQUEST_TIMEOUT_S = 30


@pytest.fixture(scope="session")
def strict_server(service_logs):
    """Low limits and an API key: the bad-input matrix, auth and schemathesis (generated requests stay cheap)."""
    args = [a for k, v in STRICT_LIMITS.items() for a in (k, str(v))]
    server = ServerProcess(service_logs, args, {"OCCUPANCY_API_KEY": TEST_API_KEY}, name="strict").start()
    yield server
    server.stop()


def inferences_running(url: str) -> float:
    """The server's `occupancy_inferences_running` gauge."""
    for line in httpx.get(url + "/metrics", timeout=10).text.splitlines():
        if line.startswith("occupancy_inferences_running "):
            return float(line.split()[1])
    return 0.0


def wait_until_computing(url: str, fut, timeout: float = 60) -> None:
    """Wait until a request sent in the future `fut` holds a compute slot (it must not have been answered yet)."""
    t0 = time.monotonic()
    while inferences_running(url) < 1:
        assert not fut.done(), fut.result().text[:500]
        assert time.monotonic() - t0 < timeout, "the request never started computing"
        time.sleep(0.02)
