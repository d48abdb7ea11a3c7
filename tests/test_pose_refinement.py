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
        ({"position_m": 0.05}, "position_m"),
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
