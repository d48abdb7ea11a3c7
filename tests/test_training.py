"""Training: a tiny model overfits one scene, resume works, and 2-process DDP keeps ranks identical."""

import json
import math
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from occupancy.config import ModelConfig, load_config
from occupancy.data import DataError, Scene, setting_cameras
from occupancy.model import build_model
from occupancy.model.network import prepare_views
from occupancy.render import RaySamples
from occupancy.train import (
    FREE_MARGIN_M,
    SURFACE_SHELL_M,
    Augmentation,
    RenderLoss,
    TrainBatch,
    TrainSampler,
    depth_labels,
    lr_at,
    prepare_batch,
    termination_nll,
    termination_window,
    train,
)

OVERFIT_STEPS = 60
OVERFIT_MIN_GAIN_DB = 3.0


def _train_args(data: Path, run: Path) -> list[str]:
    """`-m occupancy.cli train` arguments for the tiny config, quiet and single-threaded."""
    return [
        "-m",
        "occupancy.cli",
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
    cfg = load_config("tiny")
    net = build_model(ModelConfig.from_config(cfg))
    scene = Scene.load(sim_dataset / "scene_0000")
    sampler = TrainSampler([scene], 4, seed=0)
    batch = TrainBatch(setting_cameras(scene, "left_lmr"), "static_0", scene)
    views, samples, dirs, background, target, free, occupied, _ = prepare_batch(
        batch, sampler, cfg["train"], net, torch.Generator().manual_seed(0)
    )
    assert free.any() and occupied.any()
    weight = cfg["train"]["depth_weight"] if depth_weight is None else depth_weight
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
    cfg = {"lr": 5e-4, "lr_final_fraction": 0.1, "steps": 100}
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


def test_init_starts_a_fresh_run_from_a_model_and_refuses_another_model_config(sim_dataset, tmp_path):
    base = train("tiny", str(sim_dataset), str(tmp_path / "base"), steps=2, progress=False)
    tuned = train("tiny", str(sim_dataset), str(tmp_path / "tuned"), steps=0, progress=False, init=str(base))
    a, b = torch.load(base, weights_only=True), torch.load(tuned, weights_only=True)
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert b["init"] == {"path": str(base), "trained_steps": 2}
    one_step = train("tiny", str(sim_dataset), str(tmp_path / "step"), steps=1, progress=False, init=str(base))
    moved = torch.load(one_step, weights_only=True)["model"]
    assert any(not torch.equal(a["model"][k], moved[k]) for k in moved)
    wide = {**load_config("tiny"), "model": {**load_config("tiny")["model"], "mlp_width": 32}}
    (tmp_path / "wide.json").write_text(json.dumps(wide))
    with pytest.raises(DataError, match="--init"):
        train(str(tmp_path / "wide.json"), str(sim_dataset), str(tmp_path / "wide"), steps=1, init=str(base))
    with pytest.raises(DataError, match="no such model file"):
        train("tiny", str(sim_dataset), str(tmp_path / "none"), steps=1, init=str(tmp_path / "missing.pt"))


def test_weight_average_is_what_model_pt_holds_and_survives_a_resume(sim_dataset, tmp_path):
    """With ema_decay, model.pt is the running average (not the trained weights), and a resumed run continues the
    average of its checkpoint: average_3 = decay * average_2 + (1 - decay) * weights_3."""
    cfg = {**load_config("tiny"), "train": {**load_config("tiny")["train"], "ema_decay": 0.5}}
    (tmp_path / "ema.json").write_text(json.dumps(cfg))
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


@pytest.mark.parametrize(
    "aug", [Augmentation(), Augmentation(True, (0.04, -0.03, 0.0), (0.9, 1.0, 1.1))], ids=["identity", "mirror_shift"]
)
def test_augmented_batches_keep_labels_on_the_objects(sim_dataset, aug):
    """Mapped back to the scene's world, occupied-labelled samples lie in the ground-truth objects and free ones
    outside them, with and without mirroring and shifting; colours are scaled by the gain."""
    from scipy import ndimage

    cfg = load_config("tiny")
    net = build_model(ModelConfig.from_config(cfg))
    scene = Scene.load(sim_dataset / "scene_0000")
    labels, gt_grid = scene.gt_labels()
    sampler = TrainSampler([scene], 4, seed=0)
    batch = TrainBatch(setting_cameras(scene, "left_lmr"), "static_0", scene, aug)
    tcfg = {**cfg["train"], "rays_per_step": 2048, "changed_ray_fraction": 1.0}
    views, samples, _, background, target, free, occupied, _ = prepare_batch(
        batch, sampler, tcfg, net, torch.Generator().manual_seed(0)
    )
    pts = samples.points.numpy().astype(np.float64) - np.asarray(aug.shift_m)
    if aug.mirror:
        pts[..., 1] *= -1
    near_object = ndimage.binary_dilation(labels > 0, iterations=1)
    idx, inside = gt_grid.world_to_index(pts.reshape(-1, 3))
    in_object = np.zeros(len(idx), bool)
    in_object[inside] = near_object[tuple(idx[inside].T)]
    in_object = in_object.reshape(free.shape)
    assert occupied.sum() > 200 and free.sum() > 2000
    assert in_object[occupied.numpy()].mean() > 0.9
    assert in_object[free.numpy()].mean() < 0.05
    assert float(target.max()) <= 1.0 and float(background.min()) >= 0.0
    plain = prepare_views([scene.camera(batch.source_names[0])], [scene.rgb(batch.source_names[0])], 192, 108)
    expected = plain.images[0].flip(-1) if aug.mirror else plain.images[0]
    expected = expected * torch.tensor(aug.gain)[:, None, None]
    off = (views.images[0] - expected.clamp(0, 1)).abs() > 1.5 / 255  # gain before the resize: clipping differs
    assert off.float().mean() < 0.005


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


def test_occupied_weight_scales_only_the_occupied_part_of_the_depth_term(sim_dataset):
    torch.manual_seed(0)
    cfg = load_config("tiny")
    net = build_model(ModelConfig.from_config(cfg))
    scene = Scene.load(sim_dataset / "scene_0000")
    batch = TrainBatch(setting_cameras(scene, "left_mid"), "static_1", scene)
    inputs = prepare_batch(batch, TrainSampler([scene], 4, seed=0), cfg["train"], net, torch.Generator().manual_seed(0))
    with torch.no_grad():
        d0, d1, d3 = (RenderLoss(net, 0.1, 1.0, w)(*inputs)[3].item() for w in (0.0, 1.0, 3.0))
    assert d1 > d0 > 0
    assert d3 - d0 == pytest.approx(3 * (d1 - d0), rel=1e-4)
