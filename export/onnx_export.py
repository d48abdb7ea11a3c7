"""`occupancy export`: encoder.onnx + volume.onnx (opset 20, dynamic view count), renderer.pt, manifest.json.

The folder also keeps the training checkpoint (model.pt) and config it came from; the service reads neither.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch
from torch import nn

from occupancy.evaluate import json_safe
from occupancy.model import load_checkpoint
from occupancy.model.network import OccupancyNet
from occupancy.model_files import MODEL_FILES, sha256_file

OPSET = 20
CHECKPOINT_FILE = "model.pt"
CONFIG_FILE = "training_config.json"
MAX_VIEWS = 8


class EncoderGraph(nn.Module):
    """images (V, 3, H, W) normalised as in training -> features (V, 32, H/4, W/4)."""

    def __init__(self, net: OccupancyNet):
        super().__init__()
        self.encoder = net.encoder

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.encoder(images)


class VolumeGraph(nn.Module):
    """features (V, 32, h, w), images (V, 3, H, W) in [0, 1], projection (V, 3, 4), image_size (V, 2)
    -> neural volume (1, 8, nx, ny, nz)."""

    def __init__(self, net: OccupancyNet):
        super().__init__()
        self.cost_volume = net.cost_volume
        self.unet = net.unet

    def forward(self, features, images, projection, image_size):
        return self.unet(self.cost_volume(features, images, projection, image_size))


def example_inputs(net: OccupancyNet, views: int = 2) -> tuple[torch.Tensor, ...]:
    cfg = net.config
    images = torch.rand(views, 3, cfg.image_height, cfg.image_width)
    features = net.encoder(net.normalize(images))
    projection = torch.eye(3, 4).repeat(views, 1, 1)
    size = torch.tensor([[cfg.image_width, cfg.image_height]] * views, dtype=torch.float32)
    return features, images, projection, size


def export_model(
    model_path: str | Path, out: str | Path, eval_results: str | Path | None = None, version: str | None = None
) -> Path:
    """Write the serving folder for the checkpoint at `model_path` into `out`; returns the manifest path.

    `version` overrides the version of the training config (a release number given at export)."""
    import onnxruntime

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    net, ckpt = load_checkpoint(model_path)
    cfg = net.config
    views = torch.export.Dim("views", min=1, max=MAX_VIEWS)
    with torch.no_grad():
        features, images, projection, size = example_inputs(net)
        torch.onnx.export(
            EncoderGraph(net).eval(),
            (net.normalize(images),),
            dynamo=True,
            opset_version=OPSET,
            input_names=["images"],
            output_names=["features"],
            dynamic_shapes=({0: views},),
        ).save(str(out / "encoder.onnx"))
        torch.onnx.export(
            VolumeGraph(net).eval(),
            (features, images, projection, size),
            dynamo=True,
            opset_version=OPSET,
            input_names=["features", "images", "projection", "image_size"],
            output_names=["volume"],
            dynamic_shapes=({0: views}, {0: views}, {0: views}, {0: views}),
        ).save(str(out / "volume.onnx"))
    torch.save({k: v.clone() for k, v in net.field.state_dict().items()}, out / "renderer.pt")
    if Path(model_path).resolve() != (out / CHECKPOINT_FILE).resolve():
        shutil.copyfile(model_path, out / CHECKPOINT_FILE)  # the torch model, for parity checks and benchmarks
    (out / CONFIG_FILE).write_text(json.dumps(ckpt.get("config", {}), indent=2) + "\n")
    train_cfg = ckpt.get("config", {})
    manifest = {
        "name": train_cfg.get("name", "workspace-occupancy"),
        "version": version or train_cfg.get("version", "0.0.0"),
        "frame_id": "world",
        "workspace": {"bounds_min": list(cfg.bounds_min), "bounds_max": list(cfg.bounds_max)},
        "cost_volume_voxel_size": cfg.cost_volume_voxel_size,
        "sample_spacing": cfg.sample_spacing,
        "image": {
            "width": cfg.image_width,
            "height": cfg.image_height,
            "mean": list(cfg.image_mean),
            "std": list(cfg.image_std),
            "range": "RGB in [0, 1] before normalisation",
        },
        "model_config": cfg.to_dict(),
        "max_views": MAX_VIEWS,
        "opset": OPSET,
        "torch_version": torch.__version__,
        "onnxruntime_version": onnxruntime.__version__,
        "training": {
            "steps": ckpt.get("step"),
            "precision": ckpt.get("precision"),
            "train_scenes": ckpt.get("train_scene_count"),
        },
        "eval": json_safe(json.loads(Path(eval_results).read_text())) if eval_results else None,
        "files": {
            name: {"sha256": sha256_file(out / name), "bytes": (out / name).stat().st_size}
            for name in (*MODEL_FILES, CHECKPOINT_FILE, CONFIG_FILE)
        },
    }
    path = out / "manifest.json"
    path.write_text(json.dumps(manifest, indent=2, allow_nan=False) + "\n")
    return path
