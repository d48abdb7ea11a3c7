"""Training: a tiny model overfits one scene, resume works, and 2-process DDP keeps ranks identical."""

import json
import math
import os
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from occupancy.camera import Camera, intrinsics_from_fov, most_spread_views, rotation_angle_deg
from occupancy.config import DEPTH_LABEL_SOURCES, ConfigError, ModelConfig, load_config
from occupancy.data import DataError, Scene, load_split, setting_cameras, trained_view_count
from occupancy.model import build_model
from occupancy.model.network import load_checkpoint, prepare_views
from occupancy.model_files import ModelFileError
from occupancy.render import RaySamples, render_rays
from occupancy.train import (
    FREE_MARGIN_M,
    SURFACE_SHELL_M,
    Augmentation,
    DepthSensors,
    RenderLoss,
    TrainBatch,
    TrainSampler,
    batch_to,
    depth_labels,
    fused_depth_labels,
    lr_at,
    prepare_batch,
    step_views,
    termination_nll,
    termination_window,
    train,
    validation_model,
)
from occupancy_client.protocol import look_at

OVERFIT_STEPS = 60
OVERFIT_MIN_GAIN_DB = 3.0
TINY = load_config("tiny")
NO_SETTING_SHARES = {"eval_setting_shares": {"left_mid": 0.0, "stereo_mid": 0.0, "left_lmr": 0.0}}


def _rays_sampler(scene: Scene) -> TrainSampler:
    """A sampler of the tiny config that draws rays only: no augmentation."""
    return TrainSampler([scene], TINY.train, seed=0, augment=False)


def _train_args(data: Path, run: Path) -> list[str]:
    """`-m occupancy_cli train` arguments for the tiny config, quiet and single-threaded."""
    return [
        "-m",
        "occupancy_cli",
        "train",
        "--config",
        "tiny",
        "--data",
        str(data),
        "--out",
        str(run),
        "--no-progress",
        "--threads",
        "1",
    ]


@pytest.mark.parametrize("depth_weight", [0.0, None])
def test_tiny_model_overfits_one_scene(sim_dataset, depth_weight):
    """Same sources, target and rays every step, 60 steps. With the paper's RGB-only loss (depth weight 0) PSNR
    must rise by >= 3 dB; with the config's depth weight the depth term must fall below half its start."""
    torch.manual_seed(0)
    net = build_model(ModelConfig.from_config(TINY))
    scene = Scene.load(sim_dataset / "scene_0000")
    batch = TrainBatch(setting_cameras(scene, "left_lmr"), "static_0", scene)
    views, samples, dirs, background, target, free, occupied, _ = prepare_batch(
        batch, _rays_sampler(scene), TINY.train, net, torch.Generator().manual_seed(0)
    )
    assert free.any() and occupied.any()
    weight = TINY.train.depth_weight if depth_weight is None else depth_weight
    model = RenderLoss(net, 0.1, weight)
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    psnr, depth_terms = [], []
    for _ in range(OVERFIT_STEPS):
        loss, mse, _, depth = model(views, samples, dirs, background, target, free, occupied)
        opt.zero_grad()
        loss.backward()
        opt.step()
        psnr.append(-10 * math.log10(mse.item()))
        depth_terms.append(depth.item())
    if weight == 0:
        assert psnr[-1] >= psnr[0] + OVERFIT_MIN_GAIN_DB, psnr
    else:
        assert depth_terms[-1] < 0.5 * depth_terms[0], depth_terms
        assert psnr[-1] > psnr[0], psnr


def _one_ray_samples(t: list[float]) -> RaySamples:
    tt = torch.tensor([t])
    return RaySamples(tt, torch.ones_like(tt, dtype=torch.bool), torch.zeros(1, len(t), 3), tt[:, -1])


def test_depth_labels_free_in_front_occupied_shell_behind_objects_only():
    t = [0.1025 + 0.005 * k for k in range(40)]  # 0.1025 .. 0.2975 m, off the label boundaries
    samples = _one_ray_samples(t)
    t_s = 0.2
    free, occ = depth_labels(samples, np.array([t_s]), np.array([0.05]), 0.01)
    tt = np.asarray(t)
    np.testing.assert_array_equal(free[0].numpy(), tt < t_s - FREE_MARGIN_M)
    np.testing.assert_array_equal(occ[0].numpy(), (tt >= t_s) & (tt < t_s + SURFACE_SHELL_M))
    assert occ.sum() == round(SURFACE_SHELL_M / 0.005) and not (free & occ).any()
    # a table surface (z below the object height) is free in front and unlabelled behind
    free_t, occ_t = depth_labels(samples, np.array([t_s]), np.array([0.002]), 0.01)
    assert torch.equal(free_t, free) and not occ_t.any()
    # no sensor return: no labels at all
    free_n, occ_n = depth_labels(samples, np.array([np.nan]), np.array([np.nan]), 0.01)
    assert not free_n.any() and not occ_n.any()
    # invalid samples (outside the box) are never labelled
    samples.valid[0, :10] = False
    free_v, _ = depth_labels(samples, np.array([t_s]), np.array([0.05]), 0.01)
    assert not free_v[0, :10].any()


def _flat_sensors(depth_m: list[float], on_object: list[bool]) -> DepthSensors:
    """Camera 0 at x = -1 looking along +x, camera 1 at z = 1 looking down; each sees a constant depth."""
    K = intrinsics_from_fov(64, 48, 40.0, 31.5, 23.5)
    cams = [
        Camera(K, 64, 48, look_at(np.array([-1.0, 0.0, 0.0]), np.zeros(3))),
        Camera(K, 64, 48, look_at(np.array([0.0, 0.0, 1.0]), np.zeros(3), up=(1.0, 0.0, 0.0))),
    ]
    free = torch.tensor(depth_m, dtype=torch.float32)[:, None, None].expand(2, 48, 64).contiguous()
    obj = torch.where(torch.tensor(on_object)[:, None, None], free, torch.tensor(float("inf")))
    P = torch.from_numpy(np.stack([c.projection_matrix for c in cams]).astype(np.float32))
    return DepthSensors(P, torch.tensor([[64, 48], [64, 48]]), free, obj)


def test_fused_depth_labels_free_wins_over_behind_and_the_hull_is_occupied():
    sensors = _flat_sensors([1.0, 1.0], [True, True])
    points = torch.tensor(
        [
            [0.05, 0.0, 0.0],  # behind camera 0's surface (z 1.05), behind camera 1's (z 1.0): inside the hull
            [0.05, 0.0, 0.1],  # behind camera 0's surface, 10 cm in front of camera 1's: carved free
            [-0.1, 0.0, 0.0],  # in front of camera 0's surface, on camera 1's: free
            [0.05, 0.0, 0.0009],  # behind camera 0, within the free margin of camera 1: still occupied
            [-0.001, 0.0, -0.001],  # within the margin of camera 0 (z 0.999), behind camera 1: occupied
            [0.05, 3.0, 0.0],  # behind camera 0, outside both images: unseen, no label
        ]
    )
    free, occupied = fused_depth_labels(points, sensors)
    assert free.tolist() == [False, True, True, False, False, False]
    assert occupied.tolist() == [True, False, False, True, True, False]
    # behind a surface that is not an object (the table): no occupied label
    table = _flat_sensors([1.0, 1.0], [True, False])
    assert fused_depth_labels(points[:1], table)[1].tolist() == [True]
    tables = _flat_sensors([1.0, 1.0], [False, False])
    free_t, occupied_t = fused_depth_labels(points, tables)
    assert not occupied_t.any() and torch.equal(free_t, free)


def test_fused_depth_labels_of_a_simulated_scene_match_its_ground_truth(sim_dataset):
    scene = Scene.load(sim_dataset / "scene_0000")
    labels, grid = scene.gt_labels()
    sensors = _rays_sampler(scene).depth_sensors(scene)
    assert sensors.projection.shape[0] == len(scene.find("head_rgbd") + scene.find("static_rgbd"))
    centres = torch.from_numpy(grid.centers().reshape(-1, 3).astype(np.float32))
    free, occupied = fused_depth_labels(centres, sensors)
    gt = torch.from_numpy(labels.reshape(-1) > 0)
    assert gt.any()
    assert occupied[gt].float().mean() > 0.9 and free[gt].float().mean() < 0.05
    assert free[~gt].float().mean() > 0.9 and occupied[~gt].float().mean() < 0.05


def _augmented_world(points: np.ndarray, aug: Augmentation) -> np.ndarray:
    """Scene-world points (N, 3) -> the augmented world, written out by hand: mirror in y, yaw about z, shift."""
    p = points * np.array([1.0, -1.0, 1.0]) if aug.mirror else np.asarray(points, float)
    c, s = np.cos(aug.yaw_rad), np.sin(aug.yaw_rad)
    return np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1], p[:, 2]], 1) + aug.shift_m


@pytest.mark.parametrize("yaw_deg", [0.0, 20.0])
def test_augmentation_to_original_inverts_the_camera_move(yaw_deg):
    cam = Camera(
        intrinsics_from_fov(64, 48, 40.0, 31.5, 23.5), 64, 48, look_at(np.array([-1.0, 0.2, 0.5]), np.zeros(3))
    )
    aug = Augmentation(mirror=True, shift_m=(0.03, -0.02, 0.0), yaw_rad=np.deg2rad(yaw_deg))
    points = np.array([[0.1, 0.2, 0.05], [-0.2, -0.1, 0.2]])
    moved = aug.camera(cam)
    uv, z = cam.project(points)
    uv_aug, z_aug = moved.project(_augmented_world(points, aug))
    np.testing.assert_allclose(aug.pixels(uv, 64), uv_aug, atol=1e-9)
    np.testing.assert_allclose(z, z_aug, atol=1e-12)
    np.testing.assert_allclose(aug.to_original(_augmented_world(points, aug)), points, atol=1e-12)
    assert moved.T_world_cam[2, 3] == pytest.approx(cam.T_world_cam[2, 3])  # the table plane stays z = 0


def test_augmentation_draw_turns_only_when_asked_and_within_the_range():
    cfg = TINY.train.updated({"augment_mirror_probability": 0.5, "augment_shift_m": 0.05, "augment_colour_gain": 0.1})
    assert cfg.augment_yaw_deg == 0.0
    off_rng, by_hand = np.random.default_rng(3), np.random.default_rng(3)
    off = Augmentation.draw(off_rng, cfg, True)
    assert off.yaw_rad == 0.0
    by_hand.random(1 + 2 + 3)  # mirror, shift (x, y), gain (r, g, b): no draw for the yaw, so the stream is the same
    assert off_rng.random() == by_hand.random()  # as that of a config from before the yaw existed
    rng = np.random.default_rng(3)
    turning = cfg.updated({"augment_yaw_deg": 15.0})
    yaws = np.array([Augmentation.draw(rng, turning, True).yaw_rad for _ in range(200)])
    assert np.abs(yaws).max() <= np.deg2rad(15.0) and np.abs(yaws).max() > np.deg2rad(12.0)
    assert (yaws < 0).any() and (yaws > 0).any()


def test_source_scale_is_drawn_only_when_asked_and_blurs_only_the_sources():
    cfg = TINY.train.updated({"augment_mirror_probability": 0.5, "augment_shift_m": 0.05, "augment_colour_gain": 0.1})
    assert cfg.augment_source_scale_min == 1.0
    off_rng, by_hand = np.random.default_rng(4), np.random.default_rng(4)
    assert Augmentation.draw(off_rng, cfg, True).source_scale == 1.0
    by_hand.random(1 + 2 + 3)
    assert off_rng.random() == by_hand.random()  # no draw for the scale: older configs keep their random streams
    shrinking = cfg.updated({"augment_source_scale_min": 0.5})
    rng = np.random.default_rng(4)
    scales = np.array([Augmentation.draw(rng, shrinking, True).source_scale for _ in range(200)])
    assert scales.min() >= 0.5 and scales.max() <= 1.0 and scales.min() < 0.55 and scales.max() > 0.95
    checker = (255 * (np.indices((48, 64)).sum(0) % 2)[..., None].repeat(3, -1)).astype(np.uint8)  # 1 px squares
    aug = Augmentation(source_scale=0.5)
    blurred = aug.source_image(checker)
    assert blurred.shape == checker.shape and blurred.dtype == np.uint8
    assert np.abs(blurred.astype(int) - 127.5).max() <= 1  # half the pixels cannot hold 1 px squares
    np.testing.assert_array_equal(aug.image(checker), checker)  # the target's image keeps its detail
    np.testing.assert_array_equal(Augmentation().source_image(checker), checker)


def test_termination_window_holds_the_samples_near_an_object_surface_only():
    t = [0.1025 + 0.005 * k for k in range(40)]
    samples = _one_ray_samples(t)
    window = termination_window(samples, np.array([0.2]), np.array([0.05]), 0.01, 0.01)
    np.testing.assert_array_equal(window[0].numpy(), np.abs(np.asarray(t) - 0.2) <= 0.01)
    assert window.sum() == 4
    assert not termination_window(samples, np.array([0.2]), np.array([0.002]), 0.01, 0.01).any()  # the table
    assert not termination_window(samples, np.array([np.nan]), np.array([np.nan]), 0.01, 0.01).any()


def test_termination_nll_charges_fog_in_front_of_the_surface_and_ignores_rays_without_a_window():
    window = torch.zeros(3, 10, dtype=torch.bool)
    window[:2, 5:7] = True  # the third ray has no object surface
    sharp = torch.zeros(3, 10)
    sharp[:2, 5] = 1.0
    foggy = sharp.clone()
    foggy[:2, :5] = 0.15  # sums to 0.75: the D rule fires at sample 3, two samples in front of the surface
    late = torch.zeros(3, 10)
    late[:2, 8] = 1.0
    assert termination_nll(sharp, window).item() == pytest.approx(0.0, abs=1e-3)
    assert termination_nll(foggy, window).item() == pytest.approx(-5 * math.log(0.85), rel=1e-3)  # T = 0.85^5
    assert termination_nll(late, window).item() > 5.0
    sharp[2] = 0.5  # whatever the third ray holds
    assert termination_nll(sharp, window).item() == pytest.approx(0.0, abs=1e-3)


def test_cosine_schedule():
    cfg = TINY.train.updated({"lr": 5e-4, "lr_final_fraction": 0.1, "steps": 100})
    assert lr_at(0, cfg) == 5e-4
    assert math.isclose(lr_at(100, cfg), 5e-5)
    assert math.isclose(lr_at(50, cfg), 0.5 * (5e-4 + 5e-5))


def test_train_resume_and_cli(sim_dataset, tmp_path):
    """`occupancy train` runs, checkpoints, and resumes from checkpoint.pt up to the new step count."""
    run = tmp_path / "run"
    cmd = [sys.executable, *_train_args(sim_dataset, run)]
    subprocess.run([*cmd, "--steps", "2"], check=True, timeout=300)
    assert (run / "model.pt").exists() and (run / "checkpoint.pt").exists()
    subprocess.run([*cmd, "--steps", "3"], check=True, timeout=300)
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 3
    lines = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if "step" in x] == [2, 3]
    assert all(np.isfinite(x["loss"]) for x in lines if "loss" in x)


def test_a_run_resumed_after_a_crash_ends_with_the_unbroken_runs_weights(sim_dataset, tmp_path, monkeypatch):
    """A run killed right after its step-2 checkpoint and resumed draws the batches, rays and jitter the unbroken run
    draws at steps 3-4 (their RNG states are in checkpoint.pt), so both end with equal weights and averages."""
    import occupancy.train as training

    cfg = TINY.updated({"train": {"checkpoint_every": 2, "ema_decay": 0.5}})
    (tmp_path / "c.json").write_text(json.dumps(cfg.to_dict()))
    config = str(tmp_path / "c.json")
    train(config, str(sim_dataset), str(tmp_path / "unbroken"), steps=4, progress=False, precision="fp32")
    save = training.save_checkpoint

    def save_then_crash_at_step_2(path, net, opt, step, *args, **kwargs):
        save(path, net, opt, step, *args, **kwargs)
        if path.name == "checkpoint.pt" and step == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(training, "save_checkpoint", save_then_crash_at_step_2)
    with pytest.raises(KeyboardInterrupt):
        train(config, str(sim_dataset), str(tmp_path / "resumed"), steps=4, progress=False, precision="fp32")
    monkeypatch.undo()
    assert torch.load(tmp_path / "resumed" / "checkpoint.pt", weights_only=True)["step"] == 2
    train(config, str(sim_dataset), str(tmp_path / "resumed"), steps=4, progress=False, precision="fp32")
    a, b = (torch.load(tmp_path / r / "checkpoint.pt", weights_only=True) for r in ("unbroken", "resumed"))
    assert a["step"] == b["step"] == 4
    for key in ("model", "weight_average"):
        assert a[key].keys() == b[key].keys()
        assert all(torch.equal(a[key][k], b[key][k]) for k in a[key]), key


def test_a_bf16_step_with_finite_loss_but_nan_gradients_is_redone_in_fp32(sim_dataset, tmp_path, monkeypatch):
    """Under bf16 autocast the loss gains sqrt(0 * w): 0 forward, NaN gradient (the way torch's bf16 CPU kernels
    sometimes fail only in the backward pass). Every step is redone in fp32 and the weights stay finite."""
    import occupancy.train as training

    forward = training.RenderLoss.forward

    def nan_gradients_under_autocast(self, *inputs):
        loss, mse, beta, depth = forward(self, *inputs)
        if torch.is_autocast_enabled("cpu"):
            loss = loss + torch.sqrt(next(self.parameters()).sum() * 0.0)
        return loss, mse, beta, depth

    monkeypatch.setattr(training.RenderLoss, "forward", nan_gradients_under_autocast)
    model = train("tiny", str(sim_dataset), str(tmp_path / "run"), steps=3, progress=False, precision="bf16")
    lines = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert lines[-1]["step"] == 3 and lines[-1]["fp32_retries"] == 3 and np.isfinite(lines[-1]["loss"])
    assert all(torch.isfinite(v).all() for v in torch.load(model, weights_only=True)["model"].values())


def test_init_starts_a_fresh_run_from_a_model_and_refuses_another_model_config(sim_dataset, tmp_path):
    base = train("tiny", str(sim_dataset), str(tmp_path / "base"), steps=2, progress=False)
    tuned = train("tiny", str(sim_dataset), str(tmp_path / "tuned"), steps=0, progress=False, init=str(base))
    a, b = torch.load(base, weights_only=True), torch.load(tuned, weights_only=True)
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert b["init"] == {"path": str(base), "trained_steps": 2}
    one_step = train("tiny", str(sim_dataset), str(tmp_path / "step"), steps=1, progress=False, init=str(base))
    moved = torch.load(one_step, weights_only=True)["model"]
    assert any(not torch.equal(a["model"][k], moved[k]) for k in moved)
    wide = TINY.updated({"model": {"mlp_width": 32}})
    (tmp_path / "wide.json").write_text(json.dumps(wide.to_dict()))
    with pytest.raises(DataError, match="--init"):
        train(str(tmp_path / "wide.json"), str(sim_dataset), str(tmp_path / "wide"), steps=1, init=str(base))
    with pytest.raises(ModelFileError, match="missing.pt: no such model file"):
        train("tiny", str(sim_dataset), str(tmp_path / "none"), steps=1, init=str(tmp_path / "missing.pt"))


def test_init_widens_a_point_colour_model_to_a_cross_of_taps_as_the_same_function(sim_dataset, tmp_path):
    """--init from a model reading the source colours at the point's pixel into a config that reads them at a 5-tap
    cross with the view share: new inputs start at zero weight, so alpha is the base model's; the other way is
    refused, naming --init. A model file saved before the point colour options existed loads as their defaults."""
    from occupancy.train import save_checkpoint

    colour = TINY.updated({"model": {"point_colours": True}})
    torch.manual_seed(0)
    base_net = build_model(ModelConfig.from_config(colour)).eval()
    save_checkpoint(tmp_path / "base.pt", base_net, None, 0, colour)
    cross = colour.updated({"model": {"point_colour_patch_px": 1.0, "point_colour_view_share": True}})
    (tmp_path / "cross.json").write_text(json.dumps(cross.to_dict()))
    widened = train(
        str(tmp_path / "cross.json"),
        str(sim_dataset),
        str(tmp_path / "w"),
        steps=0,
        progress=False,
        init=str(tmp_path / "base.pt"),
    )
    net = load_checkpoint(widened)[0]
    assert net.field.mlp.trunk[0].in_features == base_net.field.mlp.trunk[0].in_features + 25
    scene = Scene.load(sim_dataset / "scene_0000")
    names = setting_cameras(scene, "left_lmr")
    cams = [scene.camera(n) for n in names]
    views = prepare_views(cams, [scene.rgb(n) for n in names], net.config.image_width, net.config.image_height)
    pts = torch.rand(2000, 3) * torch.tensor([0.6, 0.8, 0.3]) + torch.tensor([-0.3, -0.4, 0.0])
    with torch.no_grad():
        a = base_net.alpha(base_net.encode_volume(views), pts, views)
        b = net.alpha(net.encode_volume(views), pts, views)
    torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
    (tmp_path / "colour.json").write_text(json.dumps(colour.to_dict()))
    old = torch.load(tmp_path / "base.pt", weights_only=True)
    for key in ("point_colour_patch_px", "point_colour_view_share"):
        del old["model_config"][key]
    torch.save(old, tmp_path / "old.pt")
    train(str(tmp_path / "colour.json"), str(sim_dataset), str(tmp_path / "o"), steps=0, init=str(tmp_path / "old.pt"))
    with pytest.raises(DataError, match="--init .* cannot be widened"):
        train(str(tmp_path / "colour.json"), str(sim_dataset), str(tmp_path / "n"), steps=0, init=str(widened))


def test_init_from_a_model_of_another_image_size_starts_from_its_weights(sim_dataset, tmp_path):
    """No weight depends on the model image size: --init into a config at half the image size starts with the
    --init model's weights, and the run's model takes the new size; the anchor term, which fits the --init model's
    answers, refuses another size."""
    from occupancy.train import save_checkpoint

    torch.manual_seed(0)
    base_net = build_model(ModelConfig.from_config(TINY))
    save_checkpoint(tmp_path / "base.pt", base_net, None, 0, TINY)
    width, height = TINY.model.image_width // 2, TINY.model.image_height // 2
    half = TINY.updated({"model": {"image_width": width, "image_height": height}})
    (tmp_path / "half.json").write_text(json.dumps(half.to_dict()))
    run = train(
        str(tmp_path / "half.json"), str(sim_dataset), str(tmp_path / "h"), steps=0, init=str(tmp_path / "base.pt")
    )
    net = load_checkpoint(run)[0]
    assert (net.config.image_width, net.config.image_height) == (width, height)
    base_state = base_net.state_dict()
    for key, value in net.state_dict().items():
        torch.testing.assert_close(value, base_state[key], rtol=0, atol=0, msg=key)
    anchored = half.updated({"train": {"anchor_weight": 1.0}})  # the anchor answers at the --init model's size
    (tmp_path / "anchored.json").write_text(json.dumps(anchored.to_dict()))
    with pytest.raises(DataError, match="--anchor fits the --init model's answers at its own image size"):
        train(
            str(tmp_path / "anchored.json"),
            str(sim_dataset),
            str(tmp_path / "a"),
            steps=0,
            init=str(tmp_path / "base.pt"),
            anchor=str(sim_dataset),
        )
    wider = TINY.updated({"model": {"feature_channels": TINY.model.feature_channels + 8}})
    (tmp_path / "wider.json").write_text(json.dumps(wider.to_dict()))
    with pytest.raises(DataError, match="--init holds a model of another model config"):
        train(
            str(tmp_path / "wider.json"), str(sim_dataset), str(tmp_path / "w"), steps=0, init=str(tmp_path / "base.pt")
        )


def test_weight_average_is_what_model_pt_holds_and_survives_a_resume(sim_dataset, tmp_path):
    """With ema_decay, model.pt is the running average (not the trained weights), and a resumed run continues the
    average of its checkpoint: average_3 = decay * average_2 + (1 - decay) * weights_3."""
    cfg = TINY.updated({"train": {"ema_decay": 0.5}})
    (tmp_path / "ema.json").write_text(json.dumps(cfg.to_dict()))
    config, run = str(tmp_path / "ema.json"), tmp_path / "run"

    def average(ckpt):
        return {k.removeprefix("module."): v for k, v in ckpt["weight_average"].items() if k != "n_averaged"}

    train(config, str(sim_dataset), str(run), steps=2, progress=False, precision="fp32")
    before = torch.load(run / "checkpoint.pt", weights_only=True)
    model = torch.load(train(config, str(sim_dataset), str(run), steps=3, progress=False), weights_only=True)
    after = torch.load(run / "checkpoint.pt", weights_only=True)
    assert int(before["weight_average"]["n_averaged"]) == 2 and int(after["weight_average"]["n_averaged"]) == 3
    assert all(torch.equal(model["model"][k], v) for k, v in average(after).items())
    assert any(not torch.equal(model["model"][k], after["model"][k]) for k in after["model"])  # not the weights
    for k, v in average(after).items():
        torch.testing.assert_close(v, 0.5 * average(before)[k] + 0.5 * after["model"][k])


def test_ddp_two_ranks_end_with_identical_weights(sim_dataset, tmp_path):
    torchrun = shutil.which("torchrun", path=str(Path(sys.executable).parent))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    run = tmp_path / "ddp"
    subprocess.run(
        [torchrun, "--nproc_per_node=2", f"--master_port={port}", *_train_args(sim_dataset, run), "--steps", "2"],
        check=True,
        timeout=300,
        env=env,
    )
    events = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    check = [e for e in events if e.get("event") == "ddp_weight_check"]
    assert len(check) == 1 and len(check[0]["sha256_per_rank"]) == 2
    assert len(set(check[0]["sha256_per_rank"])) == 1


@pytest.mark.parametrize("depth_labels", ["target", "fused"])
@pytest.mark.parametrize(
    "aug",
    [
        Augmentation(),
        Augmentation(True, (0.04, -0.03, 0.0), (0.9, 1.0, 1.1)),
        Augmentation(True, (0.04, -0.03, 0.0), (0.9, 1.0, 1.1), np.deg2rad(-20.0)),
    ],
    ids=["identity", "mirror_shift", "mirror_yaw_shift"],
)
def test_augmented_batches_keep_labels_on_the_objects(sim_dataset, aug, depth_labels):
    """Mapped back to the scene's world, occupied-labelled samples lie in the ground-truth objects and free ones
    outside them, with and without mirroring, turning and shifting, for every source of depth labels; colours
    are scaled by the gain."""
    from scipy import ndimage

    net = build_model(ModelConfig.from_config(TINY))
    scene = Scene.load(sim_dataset / "scene_0000")
    labels, gt_grid = scene.gt_labels()
    sampler = _rays_sampler(scene)
    batch = TrainBatch(setting_cameras(scene, "left_lmr"), "static_0", scene, aug)
    tcfg = TINY.train.updated({"rays_per_step": 2048, "changed_ray_fraction": 1.0, "depth_labels": depth_labels})
    views, samples, _, background, target, free, occupied, _ = prepare_batch(
        batch, sampler, tcfg, net, torch.Generator().manual_seed(0)
    )
    pts = samples.points.numpy().astype(np.float64) - np.asarray(aug.shift_m)
    c, s = np.cos(aug.yaw_rad), np.sin(aug.yaw_rad)
    pts = np.stack([c * pts[..., 0] + s * pts[..., 1], -s * pts[..., 0] + c * pts[..., 1], pts[..., 2]], -1)
    if aug.mirror:
        pts[..., 1] *= -1
    idx, inside = gt_grid.world_to_index(pts.reshape(-1, 3))

    def within(voxels: np.ndarray) -> np.ndarray:
        out = np.zeros(len(idx), bool)
        out[inside] = voxels[tuple(idx[inside].T)]
        return out.reshape(free.shape)

    in_object = within(ndimage.binary_dilation(labels > 0, iterations=1))
    in_inner = within(ndimage.binary_erosion(labels > 0, iterations=1))
    assert occupied.sum() > 200 and free.sum() > 2000
    assert in_object[occupied.numpy()].mean() > 0.9
    assert in_inner[free.numpy()].mean() < 1e-3  # never inside an object
    assert in_object[free.numpy()].mean() < 0.08  # fused labels free more of the space within 1 cm of objects
    assert float(target.max()) <= 1.0 and float(background.min()) >= 0.0
    plain = prepare_views([scene.camera(batch.source_names[0])], [scene.rgb(batch.source_names[0])], 192, 108)
    expected = plain.images[0].flip(-1) if aug.mirror else plain.images[0]
    expected = expected * torch.tensor(aug.gain)[:, None, None]
    off = (views.images[0] - expected.clamp(0, 1)).abs() > 1.5 / 255  # gain before the resize: clipping differs
    assert off.float().mean() < 0.005


def test_fused_labels_fill_the_objects_where_the_target_labels_a_shell(sim_dataset):
    """fused labels the objects' whole inside and frees what any sensor sees through; the target's labels stop
    3 cm behind its surface."""
    net = build_model(ModelConfig.from_config(TINY))
    scene = Scene.load(sim_dataset / "scene_0000")
    batch = TrainBatch(setting_cameras(scene, "left_lmr"), "static_0", scene)
    labels = {}
    for mode in DEPTH_LABEL_SOURCES:
        sampler = _rays_sampler(scene)  # the same rays for each mode
        tcfg = TINY.train.updated({"rays_per_step": 2048, "changed_ray_fraction": 1.0, "depth_labels": mode})
        _, _, _, _, _, free, occupied, _ = prepare_batch(batch, sampler, tcfg, net, torch.Generator().manual_seed(0))
        assert not (free & occupied).any()
        labels[mode] = free, occupied
    (free_t, occ_t), (free_f, occ_f) = labels["target"], labels["fused"]
    assert occ_f.sum() > occ_t.sum() and free_f.sum() > free_t.sum()
    assert (free_t & occ_f).float().sum() < 0.01 * occ_f.sum()


def test_train_refuses_an_unknown_depth_label_source(sim_dataset, tmp_path):
    data = TINY.to_dict()
    data["train"]["depth_labels"] = "lidar"
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ConfigError, match=f"{re.escape(str(path))}: train.depth_labels: .*'lidar'"):
        train(str(path), str(sim_dataset), str(tmp_path / "run"), steps=1, progress=False)
    assert not (tmp_path / "run").exists()


def test_train_with_val_keeps_the_best_checkpoint(sim_dataset, tmp_path):
    """--val logs validation figures and makes model.pt the best validated checkpoint; the training data
    itself is refused as validation data."""
    val = tmp_path / "val"
    shutil.copytree(sim_dataset, val)
    run = tmp_path / "run"
    cmd = [sys.executable, *_train_args(sim_dataset, run), "--steps", "2"]
    subprocess.run([*cmd, "--val", str(val)], check=True, timeout=300)
    events = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    vals = [e for e in events if e.get("event") == "val"]
    assert [e["step"] for e in vals] == [2] and np.isfinite(vals[0]["mae_depth_m"])
    best = torch.load(run / "best.pt", weights_only=True)
    model = torch.load(run / "model.pt", weights_only=True)
    assert model["step"] == 2 and model["val"]["mae_depth_m"] == vals[0]["mae_depth_m"]
    assert model["val_scene_count"] == 3 and model["trained_steps"] == 2
    assert all(torch.equal(model["model"][k], best["model"][k]) for k in best["model"])
    bad = subprocess.run([*cmd, "--val", str(sim_dataset)], capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "--val" in bad.stderr


def test_train_joins_the_train_splits_of_several_datasets(sim_dataset, tmp_path):
    """--data A B trains on A's train scenes then B's; --train-scenes keeps the first N of the joined list; a
    folder given twice is refused."""
    second = tmp_path / "second"
    shutil.copytree(sim_dataset, second)
    per_dataset = len(load_split(sim_dataset)["train"])
    joined = tmp_path / "joined"
    cmd = [sys.executable, *_train_args(sim_dataset, joined), "--steps", "0"]
    subprocess.run([*cmd[: cmd.index("--out")], str(second), *cmd[cmd.index("--out") :]], check=True, timeout=300)
    written = json.loads((joined / "config.json").read_text())
    assert written["train_scene_count"] == 2 * per_dataset
    assert written["train_data"] == [str(sim_dataset), str(second)]
    limited = tmp_path / "limited"
    train("tiny", [str(sim_dataset), str(second)], str(limited), steps=0, train_scenes=per_dataset + 1, progress=False)
    assert json.loads((limited / "config.json").read_text())["train_scene_count"] == per_dataset + 1
    with pytest.raises(DataError, match="given twice"):
        train("tiny", [str(second), f"{second}/."], str(tmp_path / "twice"), steps=0, progress=False)


def test_occupied_weight_scales_only_the_occupied_part_of_the_depth_term(sim_dataset):
    torch.manual_seed(0)
    net = build_model(ModelConfig.from_config(TINY))
    scene = Scene.load(sim_dataset / "scene_0000")
    batch = TrainBatch(setting_cameras(scene, "left_mid"), "static_1", scene)
    inputs = prepare_batch(batch, _rays_sampler(scene), TINY.train, net, torch.Generator().manual_seed(0))
    with torch.no_grad():
        d0, d1, d3 = (RenderLoss(net, 0.1, 1.0, w)(*inputs)[3].item() for w in (0.0, 1.0, 3.0))
    assert d1 > d0 > 0
    assert d3 - d0 == pytest.approx(3 * (d1 - d0), rel=1e-4)


def test_sampler_keeps_the_views_the_engine_would_serve(sim_dataset):
    """served_views 3: the left eye at 8 head poses becomes the 3 that `most_spread_views` picks, as the engine
    builds its scene; fewer views stay as drawn."""
    scene = Scene.load(sim_dataset / "scene_0000")
    cfg = TINY.train.updated(
        {
            "eval_setting_shares": {"left_n8": 0.5, "left_mid": 0.5, "stereo_mid": 0.0, "left_lmr": 0.0},
            "served_views": 3,
        }
    )
    sampler = TrainSampler([scene], cfg, seed=0, augment=False)
    n8 = setting_cameras(scene, "left_n8")
    centre = (np.asarray(scene.grid.bounds_min) + np.asarray(scene.grid.bounds_max)) / 2
    served = [n8[i] for i in most_spread_views([scene.camera(n) for n in n8], centre, 3)]
    assert len(n8) == 8 and len(served) == 3
    drawn = [sampler.draw().source_names for _ in range(40)]
    assert {tuple(d) for d in drawn} == {tuple(served), tuple(setting_cameras(scene, "left_mid"))}
    every = TrainSampler([scene], cfg.updated({"served_views": 0}), seed=0, augment=False)
    assert max(len(every.draw().source_names) for _ in range(40)) == 8


def test_a_scene_without_a_settings_cameras_draws_that_step_as_the_others(sim_dataset, tmp_path):
    """A recorded rig without a right eye: its stereo_mid steps draw their sources as the steps without a setting
    do, instead of stopping the run."""
    one_eye = shutil.copytree(sim_dataset / "scene_0000", tmp_path / "one_eye")
    meta = json.loads((one_eye / "cameras.json").read_text())
    meta["cameras"] = [c for c in meta["cameras"] if c["role"] != "eye_right"]
    (one_eye / "cameras.json").write_text(json.dumps(meta))
    scene = Scene.load(one_eye)
    shares = {"left_mid": 0.0, "stereo_mid": 1.0, "left_lmr": 0.0}
    for pool in ("any", "eyes"):
        cfg = TINY.train.updated({"eval_setting_shares": shares, "source_pool": pool})
        sampler = TrainSampler([scene], cfg, seed=0, augment=False)
        drawn = [sampler.draw().source_names for _ in range(20)]
        assert all(names and all(n in scene.cameras for n in names) for names in drawn)
        assert len({tuple(d) for d in drawn}) > 1  # drawn, not one fixed setting
    # nor a head RGB-D camera: static_only steps (a head target) draw their sources as the others, static targets
    meta["cameras"] = [c for c in meta["cameras"] if c["role"] != "head_rgbd"]
    (one_eye / "cameras.json").write_text(json.dumps(meta))
    scene = Scene.load(one_eye)
    for pool in ("any", "eyes"):
        cfg = TINY.train.updated({"eval_setting_shares": {**shares, "static_only": 0.5, "stereo_mid": 0.5}})
        sampler = TrainSampler([scene], cfg.updated({"source_pool": pool}), seed=0, augment=False)
        batches = [sampler.draw() for _ in range(20)]
        assert all(scene.cameras[b.target_name].role == "static_rgbd" for b in batches)


def test_sampler_draws_the_evaluation_settings_at_their_shares(sim_dataset):
    scene = Scene.load(sim_dataset / "scene_0000")
    shares = {"left_mid": 0.0, "stereo_mid": 0.2, "left_lmr": 0.5}
    sampler = TrainSampler([scene], TINY.train.updated({"eval_setting_shares": shares}), seed=0, augment=False)
    draws = 2000
    exact = {name: set(setting_cameras(scene, name)) for name in shares}
    counts = dict.fromkeys(shares, 0)
    for _ in range(draws):
        sources = set(sampler.draw().source_names)
        for name, cams in exact.items():
            counts[name] += sources == cams
    for name, share in shares.items():  # random draws rarely hit a setting exactly, so these are near the shares
        assert abs(counts[name] / draws - share) < 0.04, counts
    for bad, problem in (
        ({"left_mid": 0.7, "left_lmr": 0.5}, "the shares sum to 1.35, more than 1"),
        ({"both_eyes": 0.1}, "unknown evaluation settings \\['both_eyes'\\]"),
        ({"left_mid": -0.1}, "out of range"),
    ):
        with pytest.raises(ConfigError, match=f"train.eval_setting_shares.*: {problem}"):
            TINY.updated({"train": {"eval_setting_shares": bad}}, "shares.json")


def test_batch_to_moves_every_part_of_a_batch_and_keeps_its_values(sim_dataset):
    """Every tensor of a step's inputs goes to the training device; a part left behind would fail on a GPU."""
    cfg = TINY.train.updated({"termination_weight": 0.5})  # so the batch holds a termination window too
    net = build_model(ModelConfig.from_config(TINY))
    scene = Scene.load(sim_dataset / "scene_0000")
    batch = TrainBatch(setting_cameras(scene, "stereo_mid"), "static_1", scene)
    inputs = prepare_batch(batch, _rays_sampler(scene), cfg, net, torch.Generator().manual_seed(0))
    meta = batch_to(inputs, torch.device("meta"))
    views, samples, *rest = meta
    tensors = [views.images, views.projection, views.image_size, samples.t, samples.valid, samples.points]
    assert all(t.device.type == "meta" for t in [*tensors, samples.t_exit, *rest])
    assert rest[0].dtype == torch.float32 and rest[0].shape == inputs[2].shape  # ray directions
    cpu = batch_to(inputs, torch.device("cpu"))
    assert torch.equal(cpu[2], torch.from_numpy(inputs[2]).float())
    assert all(torch.equal(a, b) for a, b in zip(cpu[3:], inputs[3:], strict=True))


def test_validation_runs_a_cpu_network_itself_with_the_training_precision():
    net = build_model(ModelConfig.from_config(TINY))
    assert validation_model(net, "bf16", "auto") == (net, "bf16")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
def test_train_refuses_cuda_without_a_gpu_and_an_unknown_device(sim_dataset, tmp_path):
    for device, message in (("cuda", "no CUDA device"), ("tpu", "Input should be 'auto', 'cpu' or 'cuda'")):
        with pytest.raises(ConfigError, match=f"train.device: .*{message}"):
            train("tiny", str(sim_dataset), str(tmp_path / device), steps=1, progress=False, device=device)
    bad = subprocess.run(
        [sys.executable, *_train_args(sim_dataset, tmp_path / "cli"), "--steps", "1", "--device", "cuda"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode != 0 and "no CUDA device" in bad.stderr


@pytest.mark.parametrize("pool", ["eyes", "any"])
def test_static_only_and_view_count_steps_take_their_evaluation_sources_and_static_only_a_head_target(
    sim_dataset, pool
):
    scene = Scene.load(sim_dataset / "scene_0000")
    shares = {"left_mid": 0.0, "stereo_mid": 0.0, "left_lmr": 0.0, "static_only": 0.5, "left_n8": 0.5}
    cfg = TINY.train.updated({"eval_setting_shares": shares, "source_pool": pool, "max_source_views": 8})
    sampler = TrainSampler([scene], cfg, seed=0, augment=False)
    static, eight = set(setting_cameras(scene, "static_only")), set(setting_cameras(scene, "left_n8"))
    heads = set(scene.find("head_rgbd"))
    counts = {"static_only": 0, "left_n8": 0}
    for _ in range(200):
        batch = sampler.draw()
        sources = set(batch.source_names)
        assert sources in (static, eight) and batch.target_name not in sources
        if sources == static:
            counts["static_only"] += 1
            assert batch.target_name in heads
        else:
            counts["left_n8"] += 1
    assert min(counts.values()) > 70, counts


def test_any_pool_draws_sources_from_every_camera_and_never_the_target(sim_dataset):
    scene = Scene.load(sim_dataset / "scene_0000")
    cfg = TINY.train.updated(
        {**NO_SETTING_SHARES, "source_pool": "any", "source_same_camera_share": 0.3, "max_source_views": 8}
    )
    sampler = TrainSampler([scene], cfg, seed=0)
    rgbd = set(scene.find("head_rgbd") + scene.find("static_rgbd"))
    roles, counts, single_role = set(), set(), 0
    for _ in range(300):
        batch = sampler.draw()
        assert batch.target_name in rgbd and batch.target_name not in batch.source_names
        assert 1 <= len(batch.source_names) <= 8 and len(set(batch.source_names)) == len(batch.source_names)
        batch_roles = {scene.cameras[n].role for n in batch.source_names}
        roles |= batch_roles
        counts.add(len(batch.source_names))
        single_role += len(batch.source_names) > 1 and len(batch_roles) == 1
    assert roles == {"eye_left", "eye_right", "head_rgbd", "static_rgbd"}
    assert counts == set(range(1, 9))
    assert single_role > 30  # the same-camera steps


def test_pose_errors_move_each_source_pose_within_the_configured_bounds(sim_dataset):
    scene = Scene.load(sim_dataset / "scene_0000")
    cfg = TINY.train.updated({**NO_SETTING_SHARES, "augment_pose_error_m": 0.004, "augment_pose_error_deg": 0.5})
    sampler = TrainSampler([scene], cfg, seed=0)
    shifts, angles = [], []
    for _ in range(50):
        batch = sampler.draw()
        assert len(batch.source_pose_errors) == len(batch.source_names)
        for name, err in zip(batch.source_names, batch.source_pose_errors, strict=True):
            moved = scene.camera(name).perturbed(err)
            delta = np.linalg.inv(scene.camera(name).T_world_cam) @ moved.T_world_cam
            shifts.append(np.linalg.norm(delta[:3, 3]))
            angles.append(rotation_angle_deg(delta))
    assert 0 < max(shifts) <= 0.004 + 1e-12 and 0 < max(angles) <= 0.5 + 1e-6
    assert TrainSampler([scene], TINY.train, seed=0).draw().source_pose_errors is None


def test_pose_error_share_leaves_the_other_steps_exact(sim_dataset):
    scene = Scene.load(sim_dataset / "scene_0000")
    errors = {**NO_SETTING_SHARES, "augment_pose_error_m": 0.004, "augment_pose_error_deg": 0.5}
    sampler = TrainSampler([scene], TINY.train.updated({**errors, "augment_pose_error_share": 0.5}), seed=0)
    perturbed = sum(sampler.draw().source_pose_errors is not None for _ in range(200))
    assert 70 < perturbed < 130
    none = TrainSampler([scene], TINY.train.updated({**errors, "augment_pose_error_share": 0.0}), seed=0)
    assert all(none.draw().source_pose_errors is None for _ in range(20))


def test_anchor_term_pulls_alpha_towards_the_anchor_and_is_flat_at_it(sim_dataset):
    """The anchor term is the binary cross-entropy of alpha against another model's alpha: zero gradient where the
    two agree, a positive term that lowers alpha where the anchor says free."""
    torch.manual_seed(0)
    net = build_model(ModelConfig.from_config(TINY))
    scene = Scene.load(sim_dataset / "scene_0000")
    batch = TrainBatch(setting_cameras(scene, "left_lmr"), "static_0", scene)
    inputs = prepare_batch(batch, _rays_sampler(scene), TINY.train, net, torch.Generator().manual_seed(0))
    plain = RenderLoss(net, 0.1, 1.0)
    anchored = RenderLoss(net, 0.1, 1.0, anchor_weight=1.0)
    with torch.no_grad():
        views, samples, dirs, background = inputs[:4]
        own_alpha = render_rays(net, net.encode_volume(views), samples, dirs, background, views)["alpha"]

    def grads(model, *extra):
        net.zero_grad()
        loss = model(*inputs, *extra)[0]
        loss.backward()
        return loss.item(), torch.cat([p.grad.flatten() for p in net.parameters() if p.grad is not None])

    base_loss, base_grad = grads(plain)
    own_loss, own_grad = grads(anchored, own_alpha)
    assert torch.allclose(own_grad, base_grad, atol=1e-5)
    assert own_loss > base_loss  # the entropy of alpha itself
    free_loss, free_grad = grads(anchored, torch.zeros_like(own_alpha))
    assert free_loss > base_loss and not torch.allclose(free_grad, base_grad, atol=1e-5)


def test_anchor_model_may_have_another_encoder_but_no_other_difference(sim_dataset, tmp_path):
    """--anchor-model: the anchor term fits a model file of the run's model config but for its encoder (a lighter
    encoder learning to answer as the one it replaces); any other difference, or no --anchor, is refused."""
    from occupancy.model.encoder import FeatureEncoder, LightEncoder
    from occupancy.train import anchor_teacher, save_checkpoint

    torch.manual_seed(0)
    teacher_net = build_model(ModelConfig.from_config(TINY))
    save_checkpoint(tmp_path / "teacher.pt", teacher_net, None, 0, TINY)
    light = TINY.updated(
        {
            "model": {"encoder_channels": [8, 8, 16, 16], "encoder_strides": [1, 2, 1, 2]},
            "train": {"anchor_weight": 1.0},
        }
    )
    teacher = anchor_teacher(str(tmp_path / "teacher.pt"), ModelConfig.from_config(light))
    assert isinstance(teacher.encoder, FeatureEncoder) and not any(p.requires_grad for p in teacher.parameters())
    for key, value in teacher.state_dict().items():
        torch.testing.assert_close(value, teacher_net.state_dict()[key], rtol=0, atol=0, msg=key)
    (tmp_path / "light.json").write_text(json.dumps(light.to_dict()))
    run = train(
        str(tmp_path / "light.json"),
        str(sim_dataset),
        str(tmp_path / "l"),
        steps=2,
        anchor=str(sim_dataset),
        anchor_model=str(tmp_path / "teacher.pt"),
        progress=False,
    )
    assert isinstance(load_checkpoint(run)[0].encoder, LightEncoder)
    assert json.loads((tmp_path / "l" / "config.json").read_text())["anchor_model"] == str(tmp_path / "teacher.pt")
    (tmp_path / "plain.json").write_text(json.dumps(light.updated({"train": {"anchor_weight": 0.0}}).to_dict()))
    with pytest.raises(DataError, match="--anchor-model: the anchor term applies to --anchor datasets"):
        train(
            str(tmp_path / "plain.json"),
            str(sim_dataset),
            str(tmp_path / "n"),
            steps=0,
            anchor_model=str(tmp_path / "teacher.pt"),
        )
    wider = TINY.updated({"model": {"feature_channels": TINY.model.feature_channels + 8}})
    save_checkpoint(tmp_path / "wider.pt", build_model(ModelConfig.from_config(wider)), None, 0, wider)
    with pytest.raises(DataError, match="another model config than --config's but for the encoder"):
        anchor_teacher(str(tmp_path / "wider.pt"), ModelConfig.from_config(light))
    with pytest.raises(DataError, match="--anchor-model is not a model file of this project"):
        anchor_teacher(str(tmp_path / "light.json"), ModelConfig.from_config(light))


def test_sampler_anchors_only_anchor_scenes_at_evaluation_settings_and_exact_poses(sim_dataset):
    scenes = [Scene.load(sim_dataset / n) for n in ("scene_0000", "scene_0001")]
    shares = {"eval_setting_shares": {"left_mid": 0.2, "stereo_mid": 0.2, "left_lmr": 0.2}}
    cfg = TINY.train.updated(
        {**shares, "augment_pose_error_m": 0.002, "augment_pose_error_deg": 0.3, "augment_pose_error_share": 0.5}
    )
    sampler = TrainSampler(scenes, cfg, seed=0, anchor_scenes=frozenset({str(scenes[0].root)}))
    settings = [set(setting_cameras(scenes[0], s)) for s in ("left_mid", "stereo_mid", "left_lmr")]
    anchored = 0
    for _ in range(200):
        batch = sampler.draw()
        if batch.anchored:
            anchored += 1
            assert batch.scene is scenes[0] and batch.source_pose_errors is None
            assert set(batch.source_names) in settings
    assert 15 < anchored < 60  # about half the scenes x 0.6 evaluation settings x half the steps exact
    shares = {"eval_setting_shares": {"left_mid": 0.2, "stereo_mid": 0.2, "left_lmr": 0.2, "static_only": 0.2}}
    cfg = cfg.updated({**shares, "anchor_weight": 1.0, "anchor_pose_error": True})
    sampler = TrainSampler(scenes, cfg, seed=0, anchor_scenes=frozenset({str(scenes[0].root)}))
    static = set(setting_cameras(scenes[0], "static_only"))
    anchored, perturbed, static_steps = 0, 0, 0
    for _ in range(200):
        batch = sampler.draw()
        static_steps += batch.scene is scenes[0] and set(batch.source_names) == static
        if batch.anchored:
            anchored += 1
            perturbed += batch.source_pose_errors is not None
            assert batch.scene is scenes[0] and set(batch.source_names) in settings  # never static_only
    assert 40 < anchored < 80 and 15 < perturbed < anchored - 15 and static_steps > 10


def test_static_only_steps_need_static_cameras_in_every_scene(sim_dataset, tmp_path):
    cfg = TINY.train.updated({"eval_setting_shares": {"static_only": 0.1}})
    TrainSampler([Scene.load(sim_dataset / "scene_0000")], cfg, seed=0)
    root = tmp_path / "scene_0000"
    shutil.copytree(sim_dataset / "scene_0000", root)
    meta = json.loads((root / "cameras.json").read_text())
    meta["cameras"] = [c for c in meta["cameras"] if c["role"] != "static_rgbd"]
    (root / "cameras.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match="cameras.json: train.eval_setting_shares.static_only: .* no static camera"):
        TrainSampler([Scene.load(root)], cfg, seed=0)


def test_the_teachers_views_of_a_perturbed_step_are_the_exact_ones(sim_dataset):
    scene = Scene.load(sim_dataset / "scene_0000")
    net = build_model(ModelConfig.from_config(TINY))
    sources = setting_cameras(scene, "left_lmr")
    errors = [np.eye(4) for _ in sources]
    for e in errors:
        e[:3, 3] = [0.003, 0.0, 0.0]
    perturbed = TrainBatch(sources, "static_0", scene, source_pose_errors=errors)
    exact = step_views(TrainBatch(sources, "static_0", scene), net)
    assert torch.equal(step_views(perturbed, net, exact_poses=True).projection, exact.projection)
    assert not torch.allclose(step_views(perturbed, net).projection, exact.projection)


def test_anchor_needs_its_weight_an_init_model_and_one_of_the_training_datasets(sim_dataset, tmp_path):
    base = train("tiny", str(sim_dataset), str(tmp_path / "base"), steps=1, progress=False)
    every_step_anchored = {"left_mid": 0.0, "stereo_mid": 0.0, "left_lmr": 1.0}  # so the 2-step run runs the teacher
    perturbed = {"anchor_pose_error": True, "augment_pose_error_m": 0.002, "augment_pose_error_deg": 0.3}
    cfg = TINY.updated({"train": {"anchor_weight": 1.0, "eval_setting_shares": every_step_anchored, **perturbed}})
    (tmp_path / "anchored.json").write_text(json.dumps(cfg.to_dict()))
    with pytest.raises(ConfigError, match="anchor_weight"):
        train("tiny", str(sim_dataset), str(tmp_path / "a"), steps=1, init=str(base), anchor=str(sim_dataset))
    with pytest.raises(ConfigError, match="anchor_weight"):
        train(str(tmp_path / "anchored.json"), str(sim_dataset), str(tmp_path / "b"), steps=1, init=str(base))
    (tmp_path / "pose.json").write_text(json.dumps(TINY.updated({"train": {"anchor_pose_error": True}}).to_dict()))
    with pytest.raises(ConfigError, match="anchor_pose_error"):
        train(str(tmp_path / "pose.json"), str(sim_dataset), str(tmp_path / "p"), steps=1)
    with pytest.raises(DataError, match="--init"):
        train(str(tmp_path / "anchored.json"), str(sim_dataset), str(tmp_path / "c"), steps=1, anchor=str(sim_dataset))
    with pytest.raises(DataError, match="not one of the --data"):
        train(
            str(tmp_path / "anchored.json"),
            str(sim_dataset),
            str(tmp_path / "d"),
            steps=1,
            init=str(base),
            anchor=str(tmp_path),
        )
    tuned = train(
        str(tmp_path / "anchored.json"),
        str(sim_dataset),
        str(tmp_path / "e"),
        steps=2,
        progress=False,
        init=str(base),
        anchor=str(sim_dataset),
    )
    assert tuned.is_file()


def test_the_most_views_a_training_step_gives():
    """`trained_view_count`: max_source_views, or more where a fixed evaluation setting with a share has more;
    static_only (every static camera of a scene) counts as the model's max_views."""
    train = TINY.to_dict()["train"]
    base = {**train, "max_source_views": 3, "eval_setting_shares": {"left_lmr": 0.2, "left_n8": 0.0}}
    assert trained_view_count(base, 8) == 3
    assert trained_view_count({**base, "eval_setting_shares": {"left_n5": 0.1}}, 8) == 5
    assert trained_view_count({**base, "eval_setting_shares": {"static_only": 0.1}}, 8) == 8
    assert trained_view_count({**base, "max_source_views": 6}, 4) == 4
    # a step keeps at most served_views; a config from before the key reads every view
    assert trained_view_count({**base, "eval_setting_shares": {"static_only": 0.1}, "served_views": 3}, 8) == 3
    static = {k: v for k, v in base.items() if k != "served_views"} | {"eval_setting_shares": {"static_only": 0.1}}
    assert trained_view_count(static, 8) == 8
