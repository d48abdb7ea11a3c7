"""Mixed good and hostile traffic against a real server, through the core of scripts/load_test.py (`run_mixed`), at
CI size: every answer is 200, a 4xx or a 503 with Retry-After, none comes later than the deadline + 1 s, each
hostile case gets its corpus status, the server logs no other 5xx, and its resident memory ends within 10 % of where
it started. No timing assertions."""

from __future__ import annotations

import importlib.util
import json

import httpx
import pytest
from service_fixtures import REPO, TEST_API_KEY, ServerProcess

_spec = importlib.util.spec_from_file_location("load_test", REPO / "scripts" / "load_test.py")
load_test = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(load_test)

DEADLINE_S = 3.0
AUTH = {"Authorization": f"Bearer {TEST_API_KEY}"}


@pytest.fixture(scope="module")
def load_server(service_logs):
    args = ["--concurrency", "1", "--queue", "2", "--request-timeout", str(DEADLINE_S)]
    server = ServerProcess(service_logs, args, {"OCCUPANCY_API_KEY": TEST_API_KEY}, name="load").start()
    yield server
    server.stop()


def test_plan_is_mixed_and_bounded():
    pool = load_test.hostile_pool(with_auth=True)
    plan = load_test.make_plan(50, 0.36, pool, seed=0)
    hostile = [e for e in plan if e is not None]
    assert len(plan) == 50 and len(hostile) == 18
    assert set(load_test.PRIORITY_CASES) <= {e[0] for e in hostile}  # the named hostile kinds come first
    assert not {e[0] for e in pool} & load_test.LIMIT_DEPENDENT
    assert not {e[0] for e in load_test.hostile_pool(with_auth=False)} & load_test.AUTH_CASES


def test_mixed_load(load_server):
    body = json.dumps(load_test.build_request("small")[0]).encode()
    headers = {"Content-Type": "application/json", **AUTH}
    load_test.warm_up(load_server.url, body, headers, DEADLINE_S)  # three 200s before the start RSS
    res = load_test.run_mixed(
        load_server.url,
        body,
        pid=load_server.proc.pid,
        api_key=TEST_API_KEY,
        clients=2,
        requests=50,
        hostile_fraction=0.36,
        max_seconds=30,
    )
    print("\n" + load_test.report(res))
    assert res["deadline_s"] == DEADLINE_S
    assert res["hostile_sent"] > 0 and res["good_sent"] > 0  # (a busy machine may answer every good one 503)
    assert not res["violations"], "\n".join(res["violations"])
    assert not res["mismatches"], "\n".join(res["mismatches"])
    assert abs(res["rss_end_mb"] - res["rss_start_mb"]) <= 0.10 * res["rss_start_mb"]
    assert httpx.get(load_server.url + "/readyz", timeout=10).status_code == 200
    assert load_test.server_errors(load_server.log_text()) == []
