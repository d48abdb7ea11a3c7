"""Deadlines over real HTTP: a request that runs past `request_timeout_s` gets 503 + Retry-After in time and frees
its slot; a slot stuck past the deadline turns /readyz, then /healthz, to 503 until it frees; SIGTERM during a
request ends the process within the grace period."""

from __future__ import annotations

import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
import uvicorn
from service_fixtures import (
    MODEL_DIR,
    ServerProcess,
    free_port,
    json_view,
    synthetic_view,
    wait_until_computing,
)

from occupancy_client.protocol import look_at
from occupancy_service.app import THREAD_EXIT_GRACE_S, create_app
from occupancy_service.settings import Settings

PNG, CAM = synthetic_view(96, 54, seed=4)


def light_request() -> dict:
    return {"views": [json_view(PNG, CAM)], "outputs": {}}


def heavy_request(views: int = 4) -> dict:
    """Seconds of compute on 2 cores: colour rendered at 76,800 depth pixels runs the MLP at every ray sample."""
    f = 0.5 * 160 / np.tan(np.deg2rad(30))
    depth = {
        "K": [[f, 0.0, 80.0], [0.0, f, 60.0], [0.0, 0.0, 1.0]],
        "width": 160,
        "height": 120,
        "T_world_cam": look_at(np.array([-0.6, 0.2, 0.5]), np.array([0.0, 0.0, 0.1])).tolist(),
        "rgb": True,
    }
    return {
        "views": [json_view(PNG, CAM)] * views,
        "outputs": {"voxels": {"voxel_size": 0.01, "encoding": ["state_u8", "visibility_u8"]}, "depth": [depth] * 4},
    }


def test_request_past_deadline_gets_503_and_frees_its_slot(service_logs):
    deadline = 1.0
    server = ServerProcess(
        service_logs, ["--concurrency", "1", "--request-timeout", str(deadline)], name="deadline"
    ).start()
    try:
        t0 = time.monotonic()
        r = httpx.post(server.url + "/occupancy", json=heavy_request(), timeout=60)
        elapsed = time.monotonic() - t0
        assert r.status_code == 503, r.text[:500]
        assert int(r.headers["retry-after"]) >= 1
        detail = r.json()["detail"][0]
        assert detail["field"] == "server" and "deadline" in detail["problem"]
        assert elapsed <= deadline + 1.0
        assert httpx.post(server.url + "/occupancy", json=light_request(), timeout=60).status_code == 200
        metrics = httpx.get(server.url + "/metrics").text
        assert 'occupancy_rejected_requests_total{reason="deadline"} 1.0' in metrics
    finally:
        server.stop()


class InProcessServer:
    """The app in this process under a real uvicorn on a loopback port, so the test can reach its state."""

    def __init__(self, settings: Settings):
        self.app = create_app(settings)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> InProcessServer:
        self.thread.start()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 180:
            try:
                if httpx.get(self.url + "/readyz", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError("in-process server not ready")

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(60)


def test_stuck_slot_turns_readiness_then_liveness_to_503_until_it_frees():
    settings = Settings(
        model_dir=str(MODEL_DIR),
        concurrency=1,
        queue=1,
        warmup=False,
        request_timeout_s=0.5,
        stuck_ready_margin_s=0.5,
        liveness_timeout_s=2.0,
    )
    stuck_s = 3.5
    with InProcessServer(settings) as server:
        adapter = server.app.state.service.adapter
        real_run = adapter.run

        def stuck_stage(prepared, deadline):  # a stage that never looks at its deadline
            time.sleep(stuck_s)
            return real_run(prepared, deadline)

        adapter.run = stuck_stage
        t0 = time.monotonic()
        r = httpx.post(server.url + "/occupancy", json=light_request(), timeout=30)
        answered = time.monotonic() - t0
        adapter.run = real_run
        assert r.status_code == 503 and "deadline" in r.json()["detail"][0]["problem"], r.text[:300]
        assert answered <= settings.request_timeout_s + 1.0
        seen = {}
        while time.monotonic() - t0 < stuck_s + 5:
            ready = httpx.get(server.url + "/readyz", timeout=5)
            alive = httpx.get(server.url + "/healthz", timeout=5)
            now = time.monotonic() - t0
            if ready.status_code == 503:
                seen.setdefault("not_ready", now)
                assert ready.json() == {"status": "not ready"}
            if alive.status_code == 503:
                seen.setdefault("not_alive", now)
            if "not_alive" in seen and ready.status_code == 200 and alive.status_code == 200:
                seen["recovered"] = now
                break
            time.sleep(0.05)
        assert set(seen) == {"not_ready", "not_alive", "recovered"}, seen
        ready_limit = settings.request_timeout_s + settings.stuck_ready_margin_s
        assert ready_limit <= seen["not_ready"] < settings.liveness_timeout_s <= seen["not_alive"] < stuck_s
        assert seen["recovered"] >= stuck_s
        assert httpx.post(server.url + "/occupancy", json=light_request(), timeout=30).status_code == 200


@pytest.mark.parametrize("grace_s", [1])
def test_sigterm_during_a_request_exits_within_the_grace_period(service_logs, grace_s):
    server = ServerProcess(
        service_logs,
        ["--concurrency", "1", "--request-timeout", "30"],
        {"OCCUPANCY_GRACEFUL_TIMEOUT_S": str(grace_s)},
        name="sigterm",
    ).start()
    with ThreadPoolExecutor(1) as pool:
        fut = pool.submit(httpx.post, server.url + "/occupancy", json=heavy_request(8), timeout=120)
        wait_until_computing(server.url, fut)
        t0 = time.monotonic()
        server.proc.send_signal(signal.SIGTERM)
        code = server.proc.wait(60)
        exited = time.monotonic() - t0
        try:
            answer = fut.result().status_code
        except httpx.HTTPError:
            answer = "closed"
    server.stop()
    print(f"\nSIGTERM during a request: exit {code} after {exited:.2f} s, the request got {answer}")
    assert exited <= grace_s + THREAD_EXIT_GRACE_S + 1.0
    assert answer == 503  # cancelled at the graceful timeout: "the server is shutting down", not a closed connection
    assert code == 0  # the computation saw its cancelled deadline: no forced exit
    assert "still running after the shutdown grace" not in server.log_text()
