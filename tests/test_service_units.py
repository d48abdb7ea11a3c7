"""Unit-level checks of the service modules (FastAPI's TestClient, no subprocess)."""

from __future__ import annotations

import base64
import json
import logging
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_fixtures import json_view, synthetic_view

from occupancy.deadline import DeadlineExceeded
from occupancy_client.protocol import ArrayError, b64decode, decode_array, encode_array, header_size, image_format
from occupancy_service.app import create_app
from occupancy_service.errors import format_loc
from occupancy_service.logs import JsonFormatter
from occupancy_service.responses import wants_npz
from occupancy_service.settings import Settings, SettingsError


@pytest.fixture(scope="module")
def client():
    app = create_app(Settings(warmup=False, concurrency=1, threads=1))
    with TestClient(app, raise_server_exceptions=False) as c:
        for _ in range(600):
            if c.get("/readyz").status_code == 200:
                break
            time.sleep(0.05)
        yield c


def test_what_a_scene_query_cached_counts_even_when_it_ends_past_its_deadline(client, monkeypatch):
    """A query that caches a distance field, then passes its deadline before the next one: the field stays on the
    scene, so the store counts it (it once counted only after a query that answered)."""
    state = client.app.state.service
    png, cam = synthetic_view()
    created = client.post("/scenes", json={"views": [json_view(png, cam)]})
    assert created.status_code == 201, created.text[:300]
    scene_id = created.json()["scene_id"]
    before = state.scenes.memory_bytes

    def cache_then_time_out(scene, prepared, cameras, deadline):
        scene.cache["field"] = np.zeros(1_000_000, np.float32)
        raise DeadlineExceeded("esdf")

    monkeypatch.setattr(state.adapter, "query", cache_then_time_out)
    r = client.post(f"/scenes/{scene_id}/query", json={"outputs": {"points": [[0.0, 0.0, 0.1]]}})
    assert r.status_code == 503, r.text[:300]
    assert state.scenes.memory_bytes == before + 4_000_000
    assert client.delete(f"/scenes/{scene_id}").status_code == 204


def test_internal_error_is_500_with_request_id(client, caplog, monkeypatch):
    """An engine fault (not client input) gives 500 with the request id, and the traceback goes to the log."""
    state = client.app.state.service

    def boom(prepared):
        raise RuntimeError("simulated engine fault")

    monkeypatch.setattr(state.adapter, "run", boom)
    png, cam = synthetic_view()
    with caplog.at_level(logging.ERROR, logger="occupancy.service"):
        r = client.post("/occupancy", json={"views": [json_view(png, cam)]}, headers={"X-Request-ID": "fault-1"})
    assert r.status_code == 500
    assert r.json()["request_id"] == "fault-1" == r.headers["x-request-id"]
    assert "simulated engine fault" not in r.text
    assert any("simulated engine fault" in (rec.exc_text or "") or rec.exc_info for rec in caplog.records)


def test_not_ready_is_503():
    app = create_app(Settings(warmup=False))
    with TestClient(app) as c:  # lifespan ran but the test answers before the loader can finish
        app.state.service.ready = False
        r = c.post("/occupancy", json={"views": []})
        assert r.status_code == 503 and "retry-after" in r.headers
        assert c.get("/readyz").status_code == 503
        assert c.get("/healthz").status_code == 200


def test_settings_from_env():
    s = Settings.from_env(
        {
            "OCCUPANCY_MAX_VOXELS": "123",
            "OCCUPANCY_CONCURRENCY": "2",
            "OCCUPANCY_WARMUP": "false",
            "OCCUPANCY_HOST": "0.0.0.0",
        }
    )
    assert s.max_voxels == 123 and s.concurrency == 2 and s.queue == 4 and s.warmup is False and s.host == "0.0.0.0"
    assert s.engine_limits().max_voxels == 123
    assert Settings.from_env(s.to_env()).max_voxels == 123
    with pytest.raises(SettingsError, match="OCCUPANCY_MAX_VOXELS"):
        Settings.from_env({"OCCUPANCY_MAX_VOXELS": "lots"})
    with pytest.raises(SettingsError, match="OCCUPANCY_CONCURRENCY"):
        Settings.from_env({"OCCUPANCY_CONCURRENCY": "0"})
    with pytest.raises(SettingsError, match="OCCUPANCY_PORT must be <= 65535, got 70000"):
        Settings.from_env({"OCCUPANCY_PORT": "70000"})
    with pytest.raises(SettingsError, match="MAX_VIEWS"):
        Settings(max_views=9)
    assert Settings.from_env({"OCCUPANCY_ONNX_PRECISION": "fp32"}).onnx_precision == "fp32"
    with pytest.raises(SettingsError, match="OCCUPANCY_ONNX_PRECISION must be auto, fp32 or int8"):
        Settings.from_env({"OCCUPANCY_ONNX_PRECISION": "fp16"})


def test_api_key_file(tmp_path):
    p = tmp_path / "k"
    p.write_text("  secret \n")
    assert Settings(api_key_file=str(p)).resolved_api_key() == "secret"
    assert Settings(api_key="direct", api_key_file=str(p)).resolved_api_key() == "direct"
    with pytest.raises(SettingsError):
        Settings(api_key_file=str(tmp_path / "missing")).resolved_api_key()


def test_array_roundtrip():
    for a in (
        np.arange(12, dtype=np.float32).reshape(3, 4),
        np.array([True, False]),
        np.zeros((2, 0, 3), np.uint8),
        np.arange(6, dtype=np.float16),
    ):
        e = encode_array(a)
        b = decode_array(e)
        assert b.dtype == a.dtype and b.shape == a.shape and np.array_equal(a, b)
    big_endian = np.arange(3, dtype=">f4")
    e = encode_array(big_endian)
    assert base64.b64decode(e["data"]) == np.arange(3, dtype="<f4").tobytes()
    with pytest.raises(ArrayError, match="needs 12"):
        decode_array({"dtype": "float32", "shape": [3], "data": base64.b64encode(b"12345").decode()})
    assert b64decode("data:image/png;base64,aGk=") == b"hi"
    assert b64decode("aGVs\nbG8=") == b"hello"
    with pytest.raises(ArrayError):
        b64decode("not base64!")


def test_image_headers():
    png, _ = synthetic_view(40, 30)
    assert image_format(png) == "png" and header_size(png) == (40, 30)
    import cv2

    ok, jpg = cv2.imencode(".jpg", np.zeros((21, 33, 3), np.uint8))
    assert image_format(jpg.tobytes()) == "jpeg" and header_size(jpg.tobytes()) == (33, 21)
    ok, prog = cv2.imencode(".jpg", np.zeros((21, 33, 3), np.uint8), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert header_size(prog.tobytes()) == (33, 21)
    assert image_format(b"GIF89a") is None and header_size(b"\x89PNG\r\n\x1a\n") is None


def test_format_loc():
    assert format_loc(("views", 2, "T_world_cam")) == "views[2].T_world_cam"
    assert format_loc(("outputs", "points", "array_form", "shape", 0)) == "outputs.points.shape[0]"
    assert format_loc(()) == "body"


def test_wants_npz():
    assert wants_npz("application/x-npz")
    assert wants_npz("application/x-npz, */*;q=0.5")
    assert not wants_npz("application/json")
    assert not wants_npz("application/json, application/x-npz")
    assert wants_npz("application/json;q=0.5, application/x-npz")
    assert not wants_npz(None) and not wants_npz("*/*")


def test_json_log_formatter():
    rec = logging.LogRecord("occupancy.access", logging.INFO, __file__, 1, "request", None, None)
    rec.fields = {"request_id": "x", "status": 200}
    out = json.loads(JsonFormatter().format(rec))
    assert out["request_id"] == "x" and out["status"] == 200 and out["level"] == "info"


def test_readyz_tells_clients_only_ready_or_not():
    app = create_app(Settings(warmup=False))
    with TestClient(app) as c:
        app.state.service.ready = False
        app.state.service.status = "failed: secret path /etc/occupancy/model"
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json() == {"status": "not ready"}


@pytest.mark.parametrize(("host", "warned"), [("0.0.0.0", True), ("127.0.0.1", False), ("::1", False)])
def test_no_key_on_a_non_loopback_address_is_a_warning_at_start(caplog, host, warned):
    with caplog.at_level(logging.WARNING, logger="occupancy.service"):
        with TestClient(create_app(Settings(warmup=False, host=host))):
            pass
    assert any("without an API key" in rec.getMessage() for rec in caplog.records) == warned


def test_an_empty_api_key_is_an_error():
    with pytest.raises(SettingsError, match="API_KEY is set but empty"):
        Settings.from_env({"OCCUPANCY_API_KEY": "  "})
    assert Settings.from_env({}).resolved_api_key() is None


def test_the_liveness_timeout_follows_the_deadline():
    assert Settings(request_timeout_s=5).liveness_timeout_s == 60
    assert Settings(request_timeout_s=30).liveness_timeout_s == 120
    with pytest.raises(SettingsError, match="LIVENESS_TIMEOUT_S"):
        Settings(request_timeout_s=30, liveness_timeout_s=31)


@pytest.mark.parametrize(
    ("given", "first_import", "expected"),
    [(None, "occupancy_service", "PASSIVE"), ("ACTIVE", "occupancy_service", "ACTIVE"), (None, "torch", "unset")],
)
def test_the_service_makes_openmp_passive_before_torch_loads_unless_told_otherwise(given, first_import, expected):
    """A fresh process that imports the service first runs torch's OpenMP passive; a policy the environment sets is
    kept; where torch loaded first the policy is left alone."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if given:
        env["OMP_WAIT_POLICY"] = given
    code = (
        f"import {first_import}, os, occupancy_service, occupancy.openmp as o, torch; "
        "print(os.environ.get('OMP_WAIT_POLICY', 'unset'), o.passive_workers())"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120, check=True)
    policy, passive = out.stdout.split()
    assert policy == expected and passive == str(expected == "PASSIVE")
