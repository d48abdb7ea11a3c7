"""Property-based API testing: schemathesis generates seeded requests from openapi/openapi.json and sends them to a
server without an API key and to one with a key (sending it), both runs at once, with every check (`--checks all`) and
the expectations of tests/schemathesis.toml: no 5xx but the documented 503 + Retry-After, no answer past the deadline,
and every status, header, content type and body as documented."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import httpx
from fuzzing import OPENAPI, schemathesis_command, schemathesis_generated, server_requests
from service_fixtures import STRICT_LIMITS, TEST_API_KEY, ServerProcess

from occupancy_service.openapi import check_refs

SEED = 20240607
MAX_EXAMPLES = 25  # per operation in the fuzzing and stateful phases; most cases come from the coverage phase
MIN_GENERATED = 150  # per run


def _start(server: ServerProcess, key: str | None, tmp_path) -> tuple[subprocess.Popen, Path, int, float]:
    """(schemathesis process, its output file, the server's request count before it, the server's deadline in s)."""
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    deadline_s = httpx.get(server.url + "/model", headers=headers, timeout=10).json()["limits"]["request_timeout_s"]
    seen = len(server_requests(server.log_text()))
    cmd = schemathesis_command(server.url, key, MAX_EXAMPLES, SEED, deadline_s)
    cwd = tmp_path / ("with-key" if key else "without-key")
    cwd.mkdir()
    output = cwd / "output.txt"
    with output.open("w") as f:
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=f, stderr=subprocess.STDOUT)
    return proc, output, seen, deadline_s


def _check(server: ServerProcess, key: str | None, proc: subprocess.Popen, output: Path, seen: int, deadline_s: float):
    out = output.read_text()
    assert proc.returncode == 0, out[-6000:]
    generated = schemathesis_generated(out)
    print(f"\nschemathesis ({'with' if key else 'without'} a key): {generated} generated cases, seed {SEED}")
    assert generated is not None and generated >= MIN_GENERATED, out[-3000:]
    # what the server saw: no 5xx but 503, none past the deadline
    answers = server_requests(server.log_text())[seen:]
    assert len(answers) >= generated
    assert not [a for a in answers if a["status"] >= 500 and a["status"] != 503], out[-3000:]
    assert max(a["duration_ms"] for a in answers) <= 1000 * (deadline_s + 2)


def test_schemathesis_without_and_with_a_key(service_logs, strict_server, tmp_path):
    """Both runs at once, each against its own server: one open, one that enforces the key (and gets it)."""
    args = [a for k, v in STRICT_LIMITS.items() for a in (k, str(v))]
    open_server = ServerProcess(service_logs, args, name="schemathesis-nokey").start()
    runs = []
    try:
        assert httpx.get(open_server.url + "/model", timeout=10).status_code == 200  # no key: open
        assert httpx.get(strict_server.url + "/model", timeout=10).status_code == 401  # the key is enforced
        runs = [(open_server, None, *_start(open_server, None, tmp_path))]
        runs.append((strict_server, TEST_API_KEY, *_start(strict_server, TEST_API_KEY, tmp_path)))
        for _, _, proc, *_ in runs:
            proc.wait(timeout=600)
        for run in runs:
            _check(*run)
    finally:
        for _, _, proc, *_ in runs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        open_server.stop()


def test_document_refs_resolve():
    """Schemathesis skips what it cannot resolve: every `$ref` of the committed document points at a component."""
    check_refs(json.loads(OPENAPI.read_text()))
