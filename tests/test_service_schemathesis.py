"""Property-based API testing: schemathesis generates seeded requests from openapi/openapi.json and sends them to a
server without an API key and to one with a key (sending it), with every check (`--checks all`) and the expectations
of tests/schemathesis.toml: no 5xx but the documented 503 + Retry-After, no answer past the deadline, and every
status, header, content type and body as documented."""

from __future__ import annotations

import json
import subprocess

import httpx
from fuzzing import OPENAPI, schemathesis_command, schemathesis_generated, server_requests
from service_fixtures import STRICT_LIMITS, TEST_API_KEY, ServerProcess

from occupancy_service.openapi import check_refs

SEED = 20240607
MAX_EXAMPLES = 25  # per operation in the fuzzing and stateful phases; most cases come from the coverage phase
MIN_GENERATED = 150  # per run


def _run(server: ServerProcess, key: str | None, tmp_path) -> None:
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    deadline_s = httpx.get(server.url + "/model", headers=headers, timeout=10).json()["limits"]["request_timeout_s"]
    seen = len(server_requests(server.log_text()))
    cmd = schemathesis_command(server.url, key, MAX_EXAMPLES, SEED, deadline_s)
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-6000:]
    generated = schemathesis_generated(out)
    print(f"\nschemathesis ({'with' if key else 'without'} a key): {generated} generated cases, seed {SEED}")
    assert generated is not None and generated >= MIN_GENERATED, out[-3000:]
    # what the server saw: no 5xx but 503, none past the deadline
    answers = server_requests(server.log_text())[seen:]
    assert len(answers) >= generated
    assert not [a for a in answers if a["status"] >= 500 and a["status"] != 503], out[-3000:]
    assert max(a["duration_ms"] for a in answers) <= 1000 * (deadline_s + 2)


def test_schemathesis_without_key(service_logs, tmp_path):
    args = [a for k, v in STRICT_LIMITS.items() for a in (k, str(v))]
    server = ServerProcess(service_logs, args, name="schemathesis-nokey").start()
    try:
        assert httpx.get(server.url + "/model", timeout=10).status_code == 200  # no key: open
        _run(server, None, tmp_path)
    finally:
        server.stop()


def test_schemathesis_with_key(strict_server, tmp_path):
    assert httpx.get(strict_server.url + "/model", timeout=10).status_code == 401  # the key is enforced
    _run(strict_server, TEST_API_KEY, tmp_path)


def test_document_refs_resolve():
    """Schemathesis skips what it cannot resolve: every `$ref` of the committed document points at a component."""
    check_refs(json.loads(OPENAPI.read_text()))
