"""`python -m occupancy_client`: outputs written, and the pose mix-up diagnosis (inverted / OpenGL axes)."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
from client_fakes import CENTRE, EYE, Recorder

import occupancy_client.cli as cli
from occupancy_client import invert_pose, look_at, pose_warnings
from occupancy_client.encoding import decode_png
from occupancy_client.geometry import OPENGL_TO_OPENCV

LO, HI = (-0.3, -0.4, 0.0), (0.3, 0.4, 0.3)


def _warn(T):
    return pose_warnings([T], [T[:3, 3]], LO, HI)


def test_good_pose_no_warning():
    assert _warn(look_at(EYE, CENTRE)) == []
    assert _warn(look_at((0.0, 0.9, 0.7), (0.0, 0.0, 0.0))) == []


def test_inverted_pose_is_named():
    T = look_at(EYE, CENTRE)
    (w,) = _warn(invert_pose(T))  # T_cam_world sent as T_world_cam
    assert "inverted" in w and "T_cam_world" in w


def test_opengl_axes_are_named():
    T = look_at(EYE, CENTRE)
    (w,) = _warn(T @ OPENGL_TO_OPENCV)  # nerfstudio / Blender camera: y up, z backwards
    assert "does not look at the workspace" in w and "OpenGL" in w


def test_far_and_below_table():
    T = look_at((3.0, 0.0, 0.5), CENTRE)
    (w,) = _warn(T)
    assert "m from the workspace centre" in w and "neither" in w
    T = look_at((0.2, 0.1, -0.4), CENTRE)
    (w,) = _warn(T)
    assert "below the table" in w


@pytest.fixture
def mock_server(monkeypatch):
    """Route the CLI's client to a MockTransport (with an optional pose tamper) and record the requests."""
    rec = Recorder()
    real = cli.OccupancyClient

    def factory(url, **kw):
        return real(url, transport=httpx.MockTransport(rec), **kw)

    monkeypatch.setattr(cli, "OccupancyClient", factory)
    return rec


def test_cli_writes_outputs(scene_dir, tmp_path, mock_server, capsys):
    out = tmp_path / "out"
    assert cli.main([str(scene_dir), "--url", "http://srv.invalid:8000", "--out", str(out)]) == 0
    printed = capsys.readouterr()
    assert "occupied voxels" in printed.out and "WARNING" not in printed.err
    (req,) = mock_server.requests
    assert str(req.url) == "http://srv.invalid:8000/occupancy" and req.headers["accept"] == "application/x-npz"
    body = json.loads(req.content)
    assert [v["name"] for v in body["views"]] == ["eye_left_07", "eye_right_07"]
    assert body["outputs"]["mesh"] is True and len(body["outputs"]["depth"]) == 2
    with np.load(out / "occupancy.npz") as z:
        assert z["state"].shape == (6, 5, 4) and z["alpha"].dtype == np.float16 and float(z["voxel_size"]) == 0.1
        np.testing.assert_allclose(z["origin"], [-0.3, -0.4, 0.0])
    mm = decode_png((out / "depth" / "eye_left_07.png").read_bytes())
    assert mm.dtype == np.uint16 and mm.shape == (27, 48) and mm[0, 0] == 0 and mm[1, 1] == 1000
    assert (out / "mesh.ply").read_bytes().startswith(b"ply")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["warnings"] == [] and set(summary["cameras"]) == {"eye_left_07", "eye_right_07"}


def test_cli_warns_about_inverted_poses(scene_dir, tmp_path, mock_server, capsys):
    meta = json.loads((scene_dir / "cameras.json").read_text())
    for c in meta["cameras"]:  # a user who wrote the COLMAP extrinsic into T_world_cam
        c["T_world_cam"] = invert_pose(np.asarray(c["T_world_cam"])).tolist()
    (scene_dir / "cameras.json").write_text(json.dumps(meta))
    assert cli.main([str(scene_dir), "--out", str(tmp_path / "o"), "--no-mesh", "--depth-cameras"]) == 0
    err = capsys.readouterr().err
    assert err.count("WARNING") == 2 and "eye_left_07" in err and "inverted" in err
    body = json.loads(mock_server.requests[0].content)
    assert "depth" not in body["outputs"] and body["outputs"]["mesh"] is False


def test_cli_reports_server_errors(scene_dir, tmp_path, monkeypatch, capsys):
    from client_fakes import error

    real = cli.OccupancyClient
    monkeypatch.setattr(
        cli, "OccupancyClient", lambda url, **kw: real(url, transport=httpx.MockTransport(Recorder(error(422))), **kw)
    )
    assert cli.main([str(scene_dir), "--out", str(tmp_path / "o")]) == 2
    assert "views[0].T_world_cam: rotation is not orthonormal" in capsys.readouterr().err
