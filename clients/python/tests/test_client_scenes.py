"""Scene handles (encode once, query many): what goes over the wire for POST /scenes, POST /scenes/{id}/query and
DELETE /scenes/{id}, and how answers and 404s decode (httpx.MockTransport, no server)."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
from client_fakes import error

from occupancy_client import SceneHandle, SceneNotFound
from occupancy_client.protocol import encode_array

SCENE = {
    "scene_id": "ab" * 16,
    "expires_at": "2026-12-22T10:00:00.000Z",
    "ttl_s": 600.0,
    "memory_bytes": 1_571_136,
    "instance": "host-1234",
    "frame_id": "world",
    "model": {"name": "m", "version": "1"},
    "cameras": [],
    "timing_ms": {"encoder": 12.5},
}


def answer(_request: httpx.Request) -> httpx.Response:
    """A query's JSON answer: alpha at one point."""
    body = {
        "request_id": "rid",
        "frame_id": "world",
        "model": {"name": "m", "version": "1"},
        "cameras": [],
        "points": {"alpha": encode_array(np.array([0.25], np.float32)), "inside": encode_array(np.array([True]))},
        "timing_ms": {"queries": 1.0},
    }
    return httpx.Response(200, json=body, headers={"x-request-id": "rid"})


def created(_request: httpx.Request) -> httpx.Response:
    return httpx.Response(201, json=SCENE, headers={"x-occupancy-instance": "host-1234"})


def test_create_query_delete_on_the_wire(make_client, recorder, view):
    recorder.script = [created, answer, httpx.Response(204)]
    client = make_client(recorder)
    with client.create_scene(view, upload="json") as scene:
        assert isinstance(scene, SceneHandle)
        assert scene.scene_id == SCENE["scene_id"] and scene.ref.instance == "host-1234"
        assert scene.expires_at.year == 2026 and scene.ref.memory_bytes == 1_571_136
        scene.query(collision=np.array([[0.0, 0.0, 0.1, 0.02]]), points=[[0.0, 0.0, 0.1]])
    create, query, delete = recorder.requests
    assert create.method == "POST" and create.url.path == "/scenes"
    body = json.loads(create.content)
    assert set(body) == {"views", "frame_id"} and "image" in body["views"][0]
    assert query.url.path == f"/scenes/{SCENE['scene_id']}/query"
    assert query.headers["x-occupancy-instance"] == "host-1234"
    outputs = json.loads(query.content)["outputs"]
    assert "voxels" not in outputs and outputs["collision"]["spheres"][0]["radius"] == 0.02
    assert query.headers["accept"] == "application/json"  # no grid asked: JSON
    assert delete.method == "DELETE" and delete.url.path == f"/scenes/{SCENE['scene_id']}"


def test_multipart_scene_upload(make_client, recorder, view):
    recorder.script = [created]
    make_client(recorder).create_scene([view, view], upload="multipart")
    req = recorder.requests[0]
    assert req.headers["content-type"].startswith("multipart/form-data")
    assert b'name="image_1"' in req.content and b'"outputs"' not in req.content


def test_a_missing_scene_is_scene_not_found_and_not_retried(make_client, recorder, view):
    gone = error(404, "scene_id", "unknown scene: it expired, ... or lives on another instance")
    recorder.script = [created, gone, gone, gone]
    client = make_client(recorder)
    scene = client.create_scene(view, upload="json")
    with pytest.raises(SceneNotFound) as e:
        scene.query(points=[[0, 0, 0]])
    assert e.value.status_code == 404 and "another instance" in str(e.value)
    assert len(recorder.requests) == 2 and client.slept == []
    with pytest.raises(SceneNotFound):
        scene.delete()
    assert scene.delete(missing_ok=True) is False


def test_a_busy_server_is_retried_for_queries(make_client, recorder, view):
    busy = error(503, "server", "at capacity", headers={"Retry-After": "1"})
    recorder.script = [created, busy, answer]
    client = make_client(recorder)
    result = client.create_scene(view, upload="json").query(points=[[0.0, 0.0, 0.1]])
    assert result.alpha_at_points.tolist() == [0.25] and client.slept == [1.0]
