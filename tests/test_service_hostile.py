"""Hostile requests against a real server (`occupancy serve`, one compute slot, a 3 s deadline): every case gets
its documented status (and, for 422, the field) within the deadline; afterwards a normal request still succeeds,
/metrics stays small and the resident memory is where it started."""

from __future__ import annotations

import re
import time

import httpx
import pytest
from request_builders import CASES, DEADLINE_S, HOSTILE_SERVER_ARGS, HOSTILE_SERVER_ENV, MAX_BODY, base, send
from service_fixtures import TEST_API_KEY, ServerProcess

AUTH = {"Authorization": f"Bearer {TEST_API_KEY}"}


@pytest.fixture(scope="module")
def hostile_server(service_logs):
    env = {"OCCUPANCY_API_KEY": TEST_API_KEY, **HOSTILE_SERVER_ENV}
    server = ServerProcess(service_logs, HOSTILE_SERVER_ARGS, env, name="hostile").start()
    yield server
    server.stop()


# the request builders and the corpus (CASES) live in tests/request_builders.py (scripts/load_test.py uses them too)


def _rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return int(re.search(r"VmRSS:\s+(\d+)", f.read()).group(1))


def _normal(server) -> httpx.Response:
    return httpx.post(server.url + "/occupancy", json=base(), headers=AUTH, timeout=60)


def test_corpus_is_big_enough():
    assert len(CASES) >= 60
    assert len({c[0] for c in CASES}) == len(CASES)


def test_hostile_corpus(hostile_server):
    server = hostile_server
    for _ in range(3):  # allocator and caches settle
        assert _normal(server).status_code == 200
    rss_start = _rss_kib(server.proc.pid)
    failures = []
    worst = 0.0
    for name, request, status, field in CASES:
        t0 = time.monotonic()
        code, _, payload = send(server.url, request, api_key=TEST_API_KEY, max_body=MAX_BODY)
        elapsed = time.monotonic() - t0
        worst = max(worst, elapsed)
        if code != status:
            failures.append(f"{name}: {code} (expected {status}) {str(payload)[:300]}")
        elif field is not None and not re.search(field, payload["detail"][0]["field"]):
            failures.append(f"{name}: field {payload['detail'][0]['field']!r} does not match {field!r}")
        if elapsed > DEADLINE_S + 1.0:
            failures.append(f"{name}: answered after {elapsed:.2f} s (deadline {DEADLINE_S} s)")
    assert not failures, "\n".join(failures)
    for _ in range(3):
        assert _normal(server).status_code == 200
    rss_end = _rss_kib(server.proc.pid)
    metrics = httpx.get(server.url + "/metrics", headers=AUTH).text
    print(
        f"\n{len(CASES)} hostile cases, slowest answer {worst:.2f} s; RSS {rss_start} -> {rss_end} KiB; "
        f"/metrics {len(metrics)} bytes"
    )
    assert len(metrics) < 100_000
    assert 'method="FOO"' not in metrics and 'method="other"' in metrics
    assert abs(rss_end - rss_start) <= 0.10 * rss_start
    assert httpx.get(server.url + "/readyz").status_code == 200
    assert '"status": 500' not in server.log_text()
