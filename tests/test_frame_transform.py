"""`occupancy.camera.FrameTransform`: the one home of the caller's-frame math."""

from __future__ import annotations

import numpy as np
import pytest

from occupancy.camera import Camera, CameraError, FrameTransform, pose_error
from occupancy_client.protocol import invert_pose, look_at


def test_round_trips_and_poses():
    T = pose_error(np.random.default_rng(0), 0.7, 61.0)
    f = FrameTransform.from_request("base_link", T)
    p = np.random.default_rng(1).normal(size=(20, 3))
    np.testing.assert_allclose(f.points_in(f.points_out(p)), p, atol=1e-12)
    np.testing.assert_allclose(f.points_out(p), p @ T[:3, :3].T + T[:3, 3], atol=1e-12)
    v = np.random.default_rng(2).normal(size=(4, 5, 3)).astype(np.float32)
    assert f.vectors_out(v).dtype == np.float32 and f.vectors_out(v).shape == v.shape
    np.testing.assert_allclose(np.linalg.norm(f.vectors_out(v), axis=-1), np.linalg.norm(v, axis=-1), rtol=1e-6)
    T_ws_cam = look_at(np.array([-0.7, 0.1, 0.5]), np.array([0.0, 0.0, 0.1]))
    T_frame_cam = T @ T_ws_cam
    np.testing.assert_allclose(f.pose_in(T_frame_cam), T_ws_cam, atol=1e-12)
    np.testing.assert_allclose(f.inverse_pose_in(invert_pose(T_frame_cam)), invert_pose(T_ws_cam), atol=1e-12)
    K = np.array([[50.0, 0, 32], [0, 50.0, 18], [0, 0, 1]])
    cam = Camera(K, 64, 36, f.pose_in(T_frame_cam))
    np.testing.assert_allclose(f.points_out(cam.center_world), T_frame_cam[:3, 3], atol=1e-12)
    origin = np.array([-0.3, -0.4, 0.0])
    G = f.grid_pose(origin)
    np.testing.assert_allclose(G[:3, 3], f.points_out(origin), atol=1e-12)
    np.testing.assert_allclose(G[:3, :3], T[:3, :3])


def test_identity_is_free_and_bad_transforms_are_refused():
    f = FrameTransform.identity()
    p = np.ones((3, 3))
    assert f.is_identity and f.points_in(p) is not None and (f.points_out(p) == p).all()
    with pytest.raises(CameraError, match="orthonormal"):
        FrameTransform.from_request("base_link", np.diag([2.0, 2.0, 2.0, 1.0]))
    with pytest.raises(CameraError) as e:
        FrameTransform.from_request("base_link", np.diag([1.0, 1.0, -1.0, 1.0]))
    assert e.value.field == "T_frame_workspace"


def test_a_plane_in_the_callers_frame_is_the_same_plane_in_the_workspace():
    T = pose_error(np.random.default_rng(5), 0.7, 61.0)
    f = FrameTransform.from_request("base_link", T)
    plane_frame = [0.3, -0.4, 2.0, 1.5]  # any normal length
    n_frame = np.array(plane_frame[:3])
    rng = np.random.default_rng(6)
    points_frame = rng.normal(size=(10, 3))
    points_frame -= ((points_frame @ n_frame - plane_frame[3]) / (n_frame @ n_frame))[:, None] * n_frame
    *n, d = f.plane_in(plane_frame)
    assert np.linalg.norm(n) == pytest.approx(1.0)
    np.testing.assert_allclose(f.points_in(points_frame) @ np.array(n), d, atol=1e-12)
    assert FrameTransform.identity().plane_in([0.0, 0.0, 4.0, 2.0]) == (0.0, 0.0, 1.0, 0.5)
    for bad, problem in (([0.0, 0.0, 1e-9, 1.0], "length"), ([0.0, 0.0, float("nan"), 0.0], "finite")):
        with pytest.raises(CameraError, match=problem) as e:
            f.plane_in(bad, "pose_refinement.table_plane")
        assert e.value.field == "pose_refinement.table_plane"
