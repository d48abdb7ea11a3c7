"""Operational behaviour over real HTTP: auth, backpressure, graceful shutdown, corrupted model, OpenAPI freshness,
request ids, structured logs and metrics."""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from service_fixtures import (
    MODEL_DIR,
    REPO,
    TEST_API_KEY,
    ServerProcess,
    clean_env,
    free_port,
    inferences_running,
    json_view,
    synthetic_view,
    wait_until_computing,
)

PNG, CAM = synthetic_view(96, 54, seed=2)


def small_request(voxel_size: float = 0.02) -> dict:
    return {"views": [json_view(PNG, CAM)], "outputs": {"voxels": {"voxel_size": voxel_size}}}


# ---------------------------------------------------------------- auth


@pytest.mark.parametrize("path", ["/model", "/metrics"])
def test_auth_get(strict_server, path):
    url = strict_server.url + path
    assert httpx.get(url).status_code == 401
    r = httpx.get(url, headers={"Authorization": "Bearer wrong-key"})
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert r.json()["detail"][0]["field"] == "Authorization"
    assert httpx.get(url, headers={"Authorization": f"Basic {TEST_API_KEY}"}).status_code == 401
    assert httpx.get(url, headers={"Authorization": f"Bearer {TEST_API_KEY}"}).status_code == 200


def test_auth_post(strict_server):
    url = strict_server.url + "/occupancy"
    assert httpx.post(url, json=small_request(0.05), timeout=60).status_code == 401
    assert (
        httpx.post(url, json=small_request(0.05), headers={"Authorization": "Bearer nope"}, timeout=60).status_code
        == 401
    )
    r = httpx.post(url, json=small_request(0.05), headers={"Authorization": f"Bearer {TEST_API_KEY}"}, timeout=60)
    assert r.status_code == 200, r.text[:500]


def test_health_stays_open(strict_server):
    assert httpx.get(strict_server.url + "/healthz").status_code == 200
    assert httpx.get(strict_server.url + "/readyz").status_code == 200


def test_model_reports_limits(strict_server):
    info = httpx.get(strict_server.url + "/model", headers={"Authorization": f"Bearer {TEST_API_KEY}"}).json()
    assert info["limits"]["max_voxels"] == 20_000 and info["limits"]["max_body_bytes"] == 1024 * 1024
    assert info["limits"]["max_points"] == 1000 and info["limits"]["max_depth_pixels"] == 20_000
    assert info["limits"]["max_image_pixels"] == 100_000 and info["limits"]["max_views"] == 8
    assert info["precision"] in ("bf16", "fp32") and info["threads"] >= 1
    assert info["onnx_precision"] == ("int8" if info["manifest"].get("int8") else "fp32")  # auto
    for name in ("encoder.onnx", "volume.onnx", "renderer.pt"):
        assert len(info["files"][name]["sha256"]) == 64
    assert info["workspace"]["bounds_min"] and info["native_voxel_size"] > 0


def test_model_reports_the_held_out_figures_next_to_the_default_rigs(strict_server):
    """The shipped model's recorded accuracy: the default rig as served, then the default rig, the rig family it
    was trained on, the held-out scenes through in-family rigs and the held-out rig family at 1 to 8 views with
    StereoSGBM on the same scenes."""
    info = httpx.get(strict_server.url + "/model", headers={"Authorization": f"Bearer {TEST_API_KEY}"}).json()
    entries = {(e["evaluation"], e["data"]): e for e in info["accuracy"]}
    served = entries[("int8.eval", "data/sim")]["settings"]["left_lmr"]
    assert served["model_mae_depth_m"] == next(
        r["mae_depth_m"]
        for r in info["manifest"]["int8"]["eval"]["rows"]
        if r["predictor"] == "model" and r["setting"] == "left_lmr"
    )
    default = entries[("int8.any_rig_eval", "data/sim")]
    family = entries[("int8.any_rig_eval", "data/rigs")]
    twin = entries[("int8.any_rig_eval", "data/heldout3_family")]
    held_out = entries[("int8.any_rig_eval", "data/heldout3")]
    assert default["rig_family_file"] is None
    assert family["rig_family_file"] == twin["rig_family_file"] == "occupancy/sim/rig_family.json"
    assert held_out["rig_family_file"] == "occupancy/sim/rig_family_heldout.json"
    assert twin["seed"] == held_out["seed"] and twin["scenes"] == held_out["scenes"]  # the same scenes
    for entry in (default, family, twin, held_out):
        assert entry["scenes"] >= 10
        assert set(entry["settings"]) >= {"left_n1", "left_n3", "left_n8", "static_only", "left_lmr_pose_error"}
        three = entry["settings"]["left_n3"]
        assert 0 < three["model_mae_depth_m"] and 0 < three["sgbm_mae_depth_m"]


def test_serve_refuses_an_empty_api_key():
    env = clean_env(OCCUPANCY_API_KEY="")
    cmd = [sys.executable, "-m", "occupancy_cli", "serve", "--port", str(free_port())]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "OCCUPANCY_API_KEY is set but empty" in proc.stderr


def test_api_key_file(tmp_path, service_logs):
    key = tmp_path / "key"
    key.write_text("file-key-42\n")
    server = ServerProcess(service_logs, ["--no-warmup"], {"OCCUPANCY_API_KEY_FILE": str(key)}, name="keyfile")
    server.start()
    try:
        assert httpx.get(server.url + "/model").status_code == 401
        assert httpx.get(server.url + "/model", headers={"Authorization": "Bearer file-key-42"}).status_code == 200
    finally:
        server.stop()


def test_connections_that_send_no_request_are_closed_and_cannot_hold_the_server(service_logs):
    """More idle sockets than max_connections (some silent, some dripping a request head) are closed after
    keep_alive_s; the server answers others meanwhile once they are gone, and /healthz stays reachable."""
    args = ["--no-warmup", "--max-connections", "8", "--keep-alive-s", "1"]
    server = ServerProcess(service_logs, args, name="idle").start()
    try:
        sockets = [socket.create_connection(("127.0.0.1", server.port), timeout=10) for _ in range(10)]
        for s in sockets[::2]:
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # a head that never ends
        time.sleep(2.5)
        for s in sockets:
            assert s.recv(1024) == b""  # closed by the server
            s.close()
        assert httpx.get(server.url + "/healthz", timeout=10).status_code == 200
    finally:
        server.stop()


# ---------------------------------------------------------------- backpressure and shutdown


@pytest.fixture(scope="module")
def overload_server(service_logs):
    server = ServerProcess(
        service_logs, ["--concurrency", "1", "--queue", "1", "--request-timeout", "60"], name="overload"
    ).start()
    yield server
    server.stop()


def test_overload_burst(overload_server):
    url = overload_server.url + "/occupancy"
    body = small_request(0.01)
    barrier = threading.Barrier(8)

    def one(_):
        with httpx.Client(timeout=300) as c:
            barrier.wait()
            return c.post(url, json=body)

    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(one, range(8)))
    codes = sorted(r.status_code for r in answers)
    print(f"\nburst of 8 at concurrency 1, queue 1: {codes}")
    assert set(codes) <= {200, 503}
    assert codes.count(200) >= 2  # the running and the queued request both finish
    assert codes.count(503) >= 1  # 8 at once cannot all fit in 1 slot + 1 queue place
    for r in answers:
        if r.status_code == 503:
            assert int(r.headers["retry-after"]) >= 1
            assert r.json()["detail"][0]["field"] == "server"
    assert httpx.get(overload_server.url + "/readyz").status_code == 200
    metrics = httpx.get(overload_server.url + "/metrics").text
    rejected = re.search(r'^occupancy_rejected_requests_total\{reason="at_capacity"\} (\S+)$', metrics, re.M)
    assert rejected and float(rejected.group(1)) >= codes.count(503)


def heavy_request() -> dict:
    """A request that computes for a few seconds on 2 cores: rendered colour runs the MLP at every ray sample."""
    body = small_request(0.01)
    body["outputs"]["voxels"]["encoding"] = ["state_u8", "visibility_u8"]
    camera = {k: CAM[k] for k in ("K", "width", "height", "T_world_cam")}
    body["outputs"]["depth"] = [{**camera, "rgb": True}] * 2
    return body


def test_healthz_answers_during_compute(overload_server):
    url = overload_server.url
    with ThreadPoolExecutor(1) as pool:
        fut = pool.submit(httpx.post, url + "/occupancy", json=heavy_request(), timeout=300)
        wait_until_computing(url, fut)
        assert httpx.get(url + "/healthz", timeout=30).status_code == 200
        assert httpx.get(url + "/readyz", timeout=30).status_code == 200
        still_computing = inferences_running(url) >= 1
        assert fut.result().status_code == 200
    assert still_computing, "the inference finished before /healthz answered"


def test_graceful_shutdown_finishes_in_flight(service_logs):
    # a drain longer than any load can make the request: the test is about finishing it, not about the timeout
    args = ["--request-timeout", "60", "--graceful-timeout-s", "120"]
    server = ServerProcess(service_logs, args, name="shutdown").start()
    with ThreadPoolExecutor(1) as pool:
        fut = pool.submit(httpx.post, server.url + "/occupancy", json=heavy_request(), timeout=300)
        wait_until_computing(server.url, fut)  # the request is computing
        server.proc.send_signal(signal.SIGTERM)
        r = fut.result()
    assert r.status_code == 200
    assert server.proc.wait(60) == 0  # drained: uvicorn's re-raised SIGTERM ends it with status 0
    server.stop()
    assert "Finished server process" in server.log_text()


# ---------------------------------------------------------------- start-up


def _corrupted_model(tmp_path):
    bad = tmp_path / "model"
    shutil.copytree(MODEL_DIR, bad)
    data = bytearray((bad / "volume.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / "volume.onnx").write_bytes(bytes(data))
    return bad


def test_refuses_corrupted_model(tmp_path):
    bad = _corrupted_model(tmp_path)
    cmd = [sys.executable, "-m", "occupancy_cli", "serve", "--model", str(bad), "--port", str(free_port())]
    proc = subprocess.run(cmd, cwd=REPO, env=clean_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert str(bad / "volume.onnx") in proc.stderr and "corrupted" in proc.stderr


def test_a_model_whose_files_pass_their_checksums_but_do_not_load_stops_the_server(tmp_path):
    """Truncated, then hashed into the manifest: the checks before start pass, the load fails; the server logs the
    file and stops, instead of staying up and never ready."""
    bad = tmp_path / "model"
    shutil.copytree(MODEL_DIR, bad)
    data = (bad / "encoder.onnx").read_bytes()[:50_000]
    (bad / "encoder.onnx").write_bytes(data)
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest["files"]["encoder.onnx"] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    (bad / "manifest.json").write_text(json.dumps(manifest))
    cmd = [sys.executable, "-m", "occupancy_cli", "serve", "--model", str(bad), "--port", str(free_port())]
    proc = subprocess.run(cmd, cwd=REPO, env=clean_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert "model load or warm-up failed" in proc.stderr and "encoder.onnx: does not load" in proc.stderr


def test_refuses_corrupted_model_in_app_startup(tmp_path):
    """Started by uvicorn directly (no CLI pre-check): the app's start-up refuses and logs the file."""
    bad = _corrupted_model(tmp_path)
    cmd = [
        sys.executable,
        "-m",
        "uvicorn",
        "occupancy_service.app:app_from_env",
        "--factory",
        "--port",
        str(free_port()),
    ]
    proc = subprocess.run(
        cmd, cwd=REPO, env=clean_env(OCCUPANCY_MODEL_DIR=str(bad)), capture_output=True, text=True, timeout=120
    )
    assert proc.returncode != 0
    assert "volume.onnx" in proc.stderr


def test_refuses_int8_of_a_model_without_it(tmp_path):
    plain = tmp_path / "model"
    shutil.copytree(MODEL_DIR, plain)
    manifest = json.loads((plain / "manifest.json").read_text())
    for name in (manifest.pop("int8", None) or {}).get("files", {}).values():
        del manifest["files"][name]
        (plain / name).unlink()
    (plain / "manifest.json").write_text(json.dumps(manifest))
    cmd = [sys.executable, "-m", "occupancy_cli", "serve", "--model", str(plain), "--onnx-precision", "int8"]
    proc = subprocess.run(cmd, cwd=REPO, env=clean_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "lists no int8 files" in proc.stderr and "ONNX_PRECISION" in proc.stderr


def test_missing_model_folder(tmp_path):
    cmd = [sys.executable, "-m", "occupancy_cli", "serve", "--model", str(tmp_path / "nope")]
    proc = subprocess.run(cmd, cwd=REPO, env=clean_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "manifest.json" in proc.stderr


def test_serve_refuses_more_views_than_the_model_takes(tmp_path):
    four = tmp_path / "model"
    shutil.copytree(MODEL_DIR, four)
    manifest = json.loads((four / "manifest.json").read_text())
    (four / "manifest.json").write_text(json.dumps({**manifest, "max_views": 4}))
    cmd = [sys.executable, "-m", "occupancy_cli", "serve", "--model", str(four), "--port", str(free_port())]
    proc = subprocess.run(cmd, cwd=REPO, env=clean_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert "max_views: 8 is over the 4 views the model takes; pass a smaller --max-views" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_openapi_is_fresh():
    from occupancy_service.app import create_app
    from occupancy_service.openapi import openapi_json
    from occupancy_service.settings import Settings

    committed = (REPO / "openapi" / "openapi.json").read_text()
    document = openapi_json(create_app(Settings()))
    assert json.loads(committed) == json.loads(document), "openapi/openapi.json is stale: run `make openapi`"


def test_openapi_cli_matches_file():
    proc = subprocess.run(
        [sys.executable, "-m", "occupancy_cli", "openapi"], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0
    assert proc.stdout == (REPO / "openapi" / "openapi.json").read_text()


# ---------------------------------------------------------------- request ids, logs, metrics


def test_request_id_and_logs(service_server):
    url = service_server.url
    r = httpx.get(url + "/healthz", headers={"X-Request-ID": "abc-123"})
    assert r.headers["x-request-id"] == "abc-123"
    generated = httpx.get(url + "/healthz").headers["x-request-id"]
    assert len(generated) == 32
    assert httpx.get(url + "/healthz", headers={"X-Request-ID": "bad id\twith spaces"}).headers["x-request-id"] != ""
    r = httpx.post(url + "/occupancy", json=small_request(), headers={"X-Request-ID": "log-me-1"}, timeout=300)
    assert r.status_code == 200 and r.json()["request_id"] == "log-me-1"
    bad = httpx.post(url + "/occupancy", json={"views": []}, headers={"X-Request-ID": "log-me-2"})
    assert bad.status_code == 422 and bad.json()["request_id"] == "log-me-2"
    time.sleep(0.2)
    lines = [json.loads(x) for x in service_server.log_text().splitlines() if x.startswith("{")]
    mine = [x for x in lines if x.get("request_id") == "log-me-1" and x.get("logger") == "occupancy.access"]
    assert len(mine) == 1
    assert mine[0]["status"] == 200 and mine[0]["timing_ms"]["encoder"] > 0 and mine[0]["duration_ms"] > 0
    err = [x for x in lines if x.get("request_id") == "log-me-2"]
    assert err and err[0]["status"] == 422 and err[0]["error"]["field"] == "views"


def _metric(text: str, name: str) -> float:
    m = re.search(rf"^{re.escape(name)} (\S+)$", text, re.M)
    return float(m.group(1)) if m else 0.0


def test_metrics(service_server):
    url = service_server.url
    ok = 'occupancy_http_requests_total{method="POST",route="/occupancy",status="200"}'
    bad = 'occupancy_rejected_requests_total{reason="invalid_input"}'
    encoder = 'occupancy_stage_duration_seconds_count{stage="encoder"}'
    before = httpx.get(url + "/metrics").text
    assert httpx.post(url + "/occupancy", json=small_request(), timeout=300).status_code == 200
    assert httpx.post(url + "/occupancy", json={"views": []}, timeout=300).status_code == 422
    after = httpx.get(url + "/metrics").text
    assert _metric(after, ok) == _metric(before, ok) + 1
    assert _metric(after, bad) == _metric(before, bad) + 1
    assert _metric(after, encoder) == _metric(before, encoder) + 1
    assert _metric(after, "occupancy_ready") == 1.0
    assert _metric(after, "occupancy_http_requests_in_flight") == 1.0  # the /metrics request itself


def test_metric_labels_are_bounded(service_server):
    url = service_server.url
    for i in range(20):
        assert httpx.request(f"MADEUP{i}", url + f"/made/up/{i}").status_code in (404, 405)
    text = httpx.get(url + "/metrics").text
    assert "MADEUP" not in text and "/made/up" not in text
    assert 'method="other",route="other"' in text


def test_unknown_route_and_method(service_server):
    r = httpx.get(service_server.url + "/nope")
    assert r.status_code == 404 and r.json()["request_id"]
    r = httpx.get(service_server.url + "/occupancy")
    assert r.status_code == 405
