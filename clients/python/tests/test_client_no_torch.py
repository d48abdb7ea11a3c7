"""The client needs httpx and numpy only: in a fresh interpreter where torch, onnxruntime (and cv2, PIL, scipy,
the project's own `occupancy` and `service` packages) cannot be imported, it still imports, encodes PNGs and talks to
a (mock) server."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

BLOCKED = ["torch", "onnxruntime", "cv2", "PIL", "scipy", "occupancy", "service"]

SITECUSTOMIZE = f"""
import importlib.abc, sys

BLOCKED = {BLOCKED!r}


class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {{name!r}} (blocked by the no-torch test)", name=name)
        return None


sys.meta_path.insert(0, Blocker())
"""

SCRIPT = """
import sys
for name in {blocked!r}:
    try:
        __import__(name)
    except ImportError:
        pass
    else:
        raise SystemExit(f"the blocker failed: {{name}} imported")

import httpx
import numpy as np

import occupancy_client
from occupancy_client import OccupancyClient, View, Voxels, InvalidRequest
from occupancy_client.encoding import decode_png
sys.path.insert(0, {tests!r})
from client_fakes import Recorder, error, K, EYE, CENTRE
from occupancy_client.protocol import look_at

rgb = np.random.default_rng(0).integers(0, 256, (27, 48, 3), dtype=np.uint8)
view = View.from_array(rgb, K, T_world_cam=look_at(EYE, CENTRE))   # PNG without Pillow or cv2
assert np.array_equal(decode_png(view.image), rgb)
try:
    View.from_array(rgb, K, T_world_cam=np.eye(4), format="jpeg")
except ImportError as e:
    assert "Pillow" in str(e)
else:
    raise SystemExit("JPEG without Pillow should fail clearly")

rec = Recorder(error(422))
with OccupancyClient("http://test.invalid", transport=httpx.MockTransport(rec)) as client:
    try:
        client.occupancy(view)
    except InvalidRequest as e:
        assert e.fields == ["views[0].T_world_cam"]
    r = client.occupancy(view, voxels=Voxels(encoding=("state_u8", "alpha_f16", "visibility_u8")), depth=[view])
assert r.format == "npz" and r.grid.state.shape == (6, 5, 4) and r.depth[0].depth.shape == (27, 48)
loaded = sorted(m for m in sys.modules if m.split(".")[0] in {blocked!r})
assert not loaded, loaded
print("OK", occupancy_client.__version__)
"""


def test_client_works_without_torch_and_onnxruntime(tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(SITECUSTOMIZE)
    tests = str(Path(__file__).parent)
    script = textwrap.dedent(SCRIPT.format(blocked=BLOCKED, tests=tests))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(site)
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.startswith("OK")
