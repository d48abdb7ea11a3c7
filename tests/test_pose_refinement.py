"""Source-pose refinement on real simulated views: it removes most of a calibration error, leaves exact poses
nearly where they are, keeps the given poses where the images cannot tell, and the engine encodes from the
refined poses."""

from __future__ import annotations

import numpy as np
import pytest

from occupancy.camera import Camera, pose_error, rotation_angle_deg
from occupancy.pose_refinement import PosePrior, refine_source_poses


def relative_errors(cameras: list[Camera], truth: list[Camera]) -> tuple[float, float]:
    """Mean over the view pairs of the relative pose's rotation (deg) and translation (m) error."""
    rot, trans = [], []
    for i in range(len(cameras)):
        for j in range(i + 1, len(cameras)):
            rel = np.linalg.inv(cameras[i].T_world_cam) @ cameras[j].T_world_cam
            rel_true = np.linalg.inv(truth[i].T_world_cam) @ truth[j].T_world_cam
            D = np.linalg.inv(rel_true) @ rel
            rot.append(rotation_angle_deg(D))
            trans.append(float(np.linalg.norm(D[:3, 3])))
    return float(np.mean(rot)), float(np.mean(trans))


@pytest.fixture(scope="module")
def lmr_views(sim_dataset):
    """The left eye at three head poses of a simulated scene: images and exact cameras."""
    from occupancy.data import Scene, setting_cameras

    scene = Scene.load(sim_dataset / "scene_0000")
    names = setting_cameras(scene, "left_lmr")
    return [scene.rgb(n) for n in names], [scene.camera(n) for n in names]


def test_refinement_removes_most_of_a_calibration_error(lmr_views):
    images, truth = lmr_views
    rng = np.random.default_rng(3)
    given = [c.perturbed(pose_error(rng, 0.002, 0.3)) for c in truth]
    result = refine_source_poses(given, images, PosePrior())
    assert result.status == "refined" and all(result.refined)
    assert min(result.matches) >= 30
    refined = result.apply(given)
    rot_before, _ = relative_errors(given, truth)
    rot_after, _ = relative_errors(refined, truth)
    assert rot_after < 0.5 * rot_before, (rot_before, rot_after)
    assert result.residual_px < 0.5 and result.given_residual_px > 3 * result.residual_px
    for T in result.T_given_refined:  # rigid, within the 4-sigma acceptance
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
        assert rotation_angle_deg(T) <= 4 * 0.3 * np.sqrt(3) and np.linalg.norm(T[:3, 3]) <= 4 * 0.002 * np.sqrt(3)


def test_exact_poses_are_kept(lmr_views):
    images, truth = lmr_views
    result = refine_source_poses(truth, images, PosePrior())
    assert result.status == "consistent" and not any(result.refined)
    assert result.given_residual_px <= 3 * result.residual_px
    assert all(np.array_equal(T, np.eye(4)) for T in result.T_given_refined)


def test_views_without_texture_keep_their_poses(lmr_views):
    images, truth = lmr_views
    flat = [np.full_like(im, 128) for im in images]
    result = refine_source_poses(truth, flat, PosePrior())
    assert result.status == "too_few_matches" and not any(result.refined)
    assert all(np.array_equal(T, np.eye(4)) for T in result.T_given_refined)
    assert [c.T_world_cam.tolist() for c in result.apply(truth)] == [c.T_world_cam.tolist() for c in truth]


def test_one_view_is_left_as_given(lmr_views):
    images, truth = lmr_views
    result = refine_source_poses(truth[:1], images[:1], PosePrior())
    assert result.status == "too_few_matches" and result.refined == [False]


def test_one_textureless_view_keeps_its_pose_while_the_others_are_refined(lmr_views):
    images, truth = lmr_views
    rng = np.random.default_rng(4)
    given = [c.perturbed(pose_error(rng, 0.002, 0.3)) for c in truth]
    result = refine_source_poses(given, [*images[:2], np.full_like(images[2], 90)], PosePrior())
    assert result.status == "refined" and result.refined == [True, True, False]
    assert np.array_equal(result.T_given_refined[2], np.eye(4))


def test_a_fit_beyond_the_prior_keeps_every_given_pose(lmr_views):
    images, truth = lmr_views
    rng = np.random.default_rng(5)
    given = [c.perturbed(pose_error(rng, 0.002, 0.6)) for c in truth]  # 12x the prior's rotation
    result = refine_source_poses(given, images, PosePrior(position_m=0.0005, rotation_deg=0.05))
    assert result.status == "rejected" and not any(result.refined)
    assert all(np.array_equal(T, np.eye(4)) for T in result.T_given_refined)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"position_m": 0.0}, "position_m"),
        ({"position_m": 5e-324}, "position_m"),  # 1 / sigma overflows: the least-squares fit would fail
        ({"position_m": 0.05}, "position_m"),
        ({"rotation_deg": 1e-300}, "rotation_deg"),
        ({"rotation_deg": -0.1}, "rotation_deg"),
        ({"rotation_deg": float("nan")}, "rotation_deg"),
        ({"rotation_deg": 5.0}, "rotation_deg"),
    ],
)
def test_the_prior_is_bounded(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PosePrior(**kwargs)


def test_the_engine_encodes_from_the_refined_poses(lmr_views):
    from occupancy.engine import OccupancyEngine, SourceView
    from occupancy.model_files import DEFAULT_MODEL_DIR

    images, truth = lmr_views
    rng = np.random.default_rng(3)
    given = [c.perturbed(pose_error(rng, 0.002, 0.3)) for c in truth]
    engine = OccupancyEngine(DEFAULT_MODEL_DIR, threads=2)
    views = [SourceView(im, c) for im, c in zip(images, given, strict=True)]
    plain = engine.encode(views)
    refined = engine.encode(views, pose_prior=PosePrior())
    assert plain.pose_refinement is None and "pose_refinement" not in plain.timing_ms
    assert refined.pose_refinement.status == "refined" and refined.timing_ms["pose_refinement"] > 0
    for k, camera in enumerate(refined.cameras):
        expected = plain.cameras[k].T_world_cam @ refined.pose_refinement.T_given_refined[k]
        np.testing.assert_allclose(camera.T_world_cam, expected, atol=1e-12)
        np.testing.assert_allclose(refined.views.projection[k].numpy(), camera.projection_matrix, rtol=1e-6)
    assert not np.allclose(plain.volume.numpy(), refined.volume.numpy())


def test_plane_homography_transfers_points_of_the_plane_between_two_cameras():
    """x_j ~ H x_i for points of the plane n . X = d seen by two cameras; points off the plane transfer elsewhere."""
    from occupancy.pose_refinement import plane_homographies, transfer_errors
    from occupancy_client.protocol import look_at

    K = np.array([[300.0, 0.0, 190.0], [0.0, 310.0, 105.0], [0.0, 0.0, 1.0]])
    cams = [
        Camera(K, 384, 216, look_at(np.array(eye), np.array([0.02, 0.01, 0.0])))
        for eye in ([-0.6, -0.05, 0.5], [-0.55, 0.07, 0.45])
    ]
    n = np.array([0.1, -0.2, 1.0])
    n /= np.linalg.norm(n)
    plane = (*n, 0.03)
    rng = np.random.default_rng(0)
    in_plane = rng.uniform(-0.1, 0.1, (50, 3))
    in_plane -= (in_plane @ n - 0.03)[:, None] * n  # onto n . X = 0.03
    above = in_plane + 0.05 * n
    T = np.stack([c.T_world_cam for c in cams])
    Ks = np.stack([K, K])
    H = plane_homographies(Ks, np.linalg.inv(Ks), T, np.array([0]), np.array([1]), plane)
    for points, on in ((in_plane, True), (above, False)):
        x_i = np.c_[cams[0].project(points)[0], np.ones(len(points))]
        x_j = np.c_[cams[1].project(points)[0], np.ones(len(points))]
        err = np.linalg.norm(transfer_errors(np.repeat(H, len(points), axis=0), x_i, x_j), axis=1)
        assert (err.max() < 1e-6) if on else (err.min() > 1.0)


def test_the_table_plane_takes_the_matches_on_the_table_and_keeps_exact_poses(lmr_views):
    """With the simulated table top (z = 0) in the prior most matches of every view count as on it, the error
    shrinks as without the plane (0.36 -> 0.078 degrees here; 0.087 without), and exact poses are still kept."""
    images, truth = lmr_views
    rng = np.random.default_rng(3)
    given = [c.perturbed(pose_error(rng, 0.002, 0.3)) for c in truth]
    table = PosePrior(table_plane_world=(0.0, 0.0, 1.0, 0.0))
    result = refine_source_poses(given, images, table)
    assert result.status == "refined" and all(result.refined)
    assert all(30 <= p <= m for p, m in zip(result.plane_matches, result.matches, strict=True))
    rot_before, _ = relative_errors(given, truth)
    rot_after, _ = relative_errors(result.apply(given), truth)
    assert rot_after < 0.4 * rot_before, (rot_before, rot_after)
    exact = refine_source_poses(truth, images, table)
    assert exact.status == "consistent" and not any(exact.refined)
    assert refine_source_poses(given, images, PosePrior()).plane_matches is None


def test_a_table_plane_needs_a_unit_normal():
    with pytest.raises(ValueError, match="table_plane_world"):
        PosePrior(table_plane_world=(0.0, 0.0, 2.0, 0.0))
