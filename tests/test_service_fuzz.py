"""Hypothesis against a live server (`strict_server`: low limits, a key): valid-looking requests that get past image
decoding (tests/fuzzing.py) get 200 with the documented shapes when every part is within the documented limits,
422 naming one of the offending fields when one is past them, or 503 with Retry-After; each within the deadline plus
2 s. Plus the regressions the fuzzing found (fields named in 422s)."""

from __future__ import annotations

import base64
import json

import httpx
import numpy as np
import pytest
from fuzzing import (
    WORKSPACE_MAX,
    WORKSPACE_MIN,
    Grades,
    check_answer,
    encode_image,
    fuzz_cases,
    look_at,
    send,
)
from fuzzing import FuzzCase as Case
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from service_fixtures import TEST_API_KEY

AUTH = {"Authorization": f"Bearer {TEST_API_KEY}"}
EXAMPLES = 70


@pytest.fixture(scope="module")
def target(strict_server):
    model = httpx.get(strict_server.url + "/model", headers=AUTH, timeout=10).json()
    # the strategies aim at the shipped model's workspace
    assert model["workspace"] == {"bounds_min": WORKSPACE_MIN.tolist(), "bounds_max": WORKSPACE_MAX.tolist()}
    with httpx.Client() as client:
        yield strict_server.url, model["limits"], client


@settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(data=st.data())
def test_valid_looking_requests(target, data):
    url, limits, client = target
    case = data.draw(fuzz_cases(limits), label="case")
    answer = send(client, url, case, AUTH, timeout=limits["request_timeout_s"] + 6)
    event(f"{case.kind} -> {answer.status}")  # the mix, with --hypothesis-show-statistics
    problems = check_answer(case, answer, limits["request_timeout_s"])
    assert not problems, f"{answer.status}: {problems}"


# ---------------------------------------------------------------- regressions (each found by the fuzzing)


def _png(width: int, height: int) -> tuple[bytes, str]:
    rgb = np.random.default_rng(0).integers(0, 256, (height, width, 3), dtype=np.uint8)
    return encode_image(rgb, "png")


def _camera(width: int, height: int, eye=(-0.7, 0.0, 0.55), pose: str = "T_world_cam") -> dict:
    f = 0.5 * width / np.tan(np.deg2rad(30))
    T = look_at(np.asarray(eye, float), np.array([0.0, 0.0, 0.1]), 0.0)
    return {
        "K": [[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]],
        "width": width,
        "height": height,
        pose: (T if pose == "T_world_cam" else np.linalg.inv(T)).tolist(),
    }


def _case(transport: str, view: dict, image: tuple[bytes, str], outputs: dict, bad: str) -> Case:
    if transport == "json":
        view = {**view, "image": base64.b64encode(image[0]).decode()}
    return Case(transport, False, {"views": [view], "outputs": outputs}, [image], Grades(bad={bad}))


FAR = (-20.0, 0.0, 0.5)
SMALL = {"voxels": {"voxel_size": 0.05}}
REGRESSIONS = {
    # the multipart image part is image_0: views[0] has no `image` there
    "multipart_over_pixel_limit": ("multipart", _camera(400, 300), _png(64, 36), SMALL, "image_0"),
    "multipart_undecodable": ("multipart", _camera(64, 36), (_png(64, 36)[0][:200], "image/png"), SMALL, "image_0"),
    # the pose field the request gave, not T_world_cam
    "source_T_cam_world_far": (
        "json",
        _camera(64, 36, FAR, "T_cam_world"),
        _png(64, 36),
        SMALL,
        "views[0].T_cam_world",
    ),
    "depth_T_cam_world_far": (
        "json",
        _camera(64, 36),
        _png(64, 36),
        {"depth": [_camera(8, 8, FAR, "T_cam_world")]},
        "outputs.depth[0].T_cam_world",
    ),
    # the mesh has no voxel_size of its own: outputs.mesh
    "mesh_over_voxel_limit": ("json", _camera(64, 36), _png(64, 36), {"mesh": True}, "outputs.mesh"),
}


@pytest.mark.parametrize("name", sorted(REGRESSIONS))
def test_regression_fields(strict_server, name):
    transport, view, image, outputs, field = REGRESSIONS[name]
    case = _case(transport, view, image, outputs, field)
    with httpx.Client() as client:
        answer = send(client, strict_server.url, case, AUTH)
    assert answer.status == 422, answer.body[:500]
    assert json.loads(answer.body)["detail"][0]["field"] == field
    assert check_answer(case, answer, 5.0) == []
