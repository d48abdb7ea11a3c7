"""Unit tests of the client: httpx.MockTransport only, no server, no torch."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))  # client_fakes

from client_fakes import CENTRE, EYE, K, Recorder  # noqa: E402

from occupancy_client import OccupancyClient, View, look_at  # noqa: E402


@pytest.fixture
def rgb() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (27, 48, 3), dtype=np.uint8)


@pytest.fixture
def view(rgb) -> View:
    return View.from_array(rgb, K, T_world_cam=look_at(EYE, CENTRE), name="cam0")


@pytest.fixture
def recorder() -> Recorder:
    return Recorder()


@pytest.fixture
def make_client():
    """make_client(handler, jitter=..., **kw) -> OccupancyClient on a MockTransport; sleeps are recorded in `.slept`,
    not slept. `jitter(low, high)` replaces the retry waits' random jitter; the default returns `low` (no jitter)."""
    import httpx

    clients = []

    def make(handler, jitter=lambda low, high: low, **kw):
        c = OccupancyClient("http://test.invalid", transport=httpx.MockTransport(handler), **kw)
        c.slept = []
        now = [0.0]

        def fake_sleep(seconds):  # recorded, not slept; the client's clock moves on instead
            c.slept.append(seconds)
            now[0] += seconds

        c._sleep = fake_sleep
        c.core.clock = lambda: now[0]
        c.core.jitter = jitter
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.close()


@pytest.fixture
def scene_dir(tmp_path) -> Path:
    """A scene folder in the project's data format: cameras.json (workspace + two eye cameras) + rgb/<camera>.png."""
    import json

    import cv2

    root = tmp_path / "scene"
    (root / "rgb").mkdir(parents=True)
    cams = []
    for i, (name, role, dy) in enumerate([("eye_left_07", "eye_left", 0.03), ("eye_right_07", "eye_right", -0.03)]):
        img = np.random.default_rng(i).integers(0, 256, (27, 48, 3), dtype=np.uint8)
        cv2.imwrite(str(root / "rgb" / f"{name}.png"), img[..., ::-1])
        cams.append(
            {
                "name": name,
                "role": role,
                "head_pose": 7,
                "K": K.tolist(),
                "width": 48,
                "height": 27,
                "T_world_cam": look_at((EYE[0], dy, EYE[2]), CENTRE).tolist(),
                "distortion": None,
            }
        )
    meta = {
        "frame_id": "world",
        "workspace": {"bounds_min": [-0.3, -0.4, 0.0], "bounds_max": [0.3, 0.4, 0.3], "voxel_size": 0.01},
        "cameras": cams,
    }
    (root / "cameras.json").write_text(json.dumps(meta))
    return root
