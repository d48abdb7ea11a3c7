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
import torch

from occupancy.config import ModelConfig, load_config
from occupancy.data import Scene
from occupancy.model import build_model
from occupancy.train import RenderLoss, TrainBatch, TrainSampler, lr_at, prepare_batch, setting_cameras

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


def test_tiny_model_overfits_one_scene(sim_dataset):
    """Same sources, target and rays every step: PSNR must rise by >= 3 dB within 60 steps."""
    torch.manual_seed(0)
    cfg = load_config("tiny")
    net = build_model(ModelConfig.from_config(cfg))
    scene = Scene.load(sim_dataset / "scene_0000")
    sampler = TrainSampler([scene], 4, seed=0)
    batch = TrainBatch(setting_cameras(scene, "left_lmr"), "static_0", scene)
    views, samples, dirs, background, target = prepare_batch(
        batch, sampler, cfg["train"], net, torch.Generator().manual_seed(0)
    )
    model = RenderLoss(net, 0.1)
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    psnr = []
    for _ in range(OVERFIT_STEPS):
        loss, mse, _ = model(views, samples, dirs, background, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        psnr.append(-10 * math.log10(mse.item()))
    assert psnr[-1] >= psnr[0] + OVERFIT_MIN_GAIN_DB, psnr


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
