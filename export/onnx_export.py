"""`occupancy export`: encoder.onnx + volume.onnx (opset 20, dynamic view count), renderer.pt, manifest.json.

The folder also keeps the training checkpoint (model.pt) and config it came from; the service reads neither.
"""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import onnx.utils
import torch
import torch.nn.functional as F
from torch import nn

from occupancy.data import trained_view_count
from occupancy.evaluate import json_safe
from occupancy.model import load_checkpoint
from occupancy.model.network import OccupancyNet
from occupancy.model_files import DENSITY_HEAD_FILE, MODEL_FILES, file_entry

OPSET = 20
CHECKPOINT_FILE = "model.pt"
CONFIG_FILE = "training_config.json"


class VolumeGraph(nn.Module):
    """features (V, 32, h, w), images (V, 3, H, W) in [0, 1], projection (V, 3, 4), image_size (V, 2)
    -> neural volume (1, 8, nx, ny, nz)."""

    def __init__(self, net: OccupancyNet):
        super().__init__()
        self.cost_volume = net.cost_volume
        self.unet = net.unet

    def forward(self, features, images, projection, image_size):
        return self.unet(self.cost_volume(features, images, projection, image_size))


class GroupNormAsLayerNorm(nn.Module):
    """The function of an nn.GroupNorm on (N, C, H, W), written as a LayerNormalization over each group and the
    per-channel affine as a depthwise 1x1 convolution. torch exports GroupNorm as InstanceNormalization on a
    reshaped tensor, then a Mul and an Add; onnxruntime runs this form in its blocked layout with the ReLU after it
    fused into the convolution: the encoder 63 -> 54 ms for 3 views (docs/engine.md, "Fast paths")."""

    def __init__(self, norm: nn.GroupNorm):
        super().__init__()
        self.groups, self.eps = norm.num_groups, norm.eps
        self.weight, self.bias = norm.weight, norm.bias

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, h, w = x.shape
        grouped = x.reshape(n, self.groups, (c // self.groups) * h * w)
        y = F.layer_norm(grouped, grouped.shape[-1:], eps=self.eps).reshape(n, c, h, w)
        return F.conv2d(y, self.weight.reshape(c, 1, 1, 1), self.bias, groups=c)


def with_groupnorm_as_layernorm(module: nn.Module) -> nn.Module:
    """A copy of `module` with every affine nn.GroupNorm replaced by a GroupNormAsLayerNorm."""
    module = copy.deepcopy(module)
    for name, child in list(module.named_modules()):
        if isinstance(child, nn.GroupNorm) and child.affine:
            parent_name, _, attr = name.rpartition(".")
            setattr(module.get_submodule(parent_name), attr, GroupNormAsLayerNorm(child))
    return module


def export_encoder(encoder: nn.Module, path: Path, height: int, width: int, max_views: int) -> None:
    """Write an encoder (images (V, 3, height, width) normalised -> features) as an ONNX graph (opset OPSET) with a
    dynamic view count up to `max_views`: the trained FeatureEncoder or a distilled LightEncoder, its GroupNorms
    as `GroupNormAsLayerNorm`."""
    views = torch.export.Dim("views", min=1, max=max_views)
    with torch.no_grad():
        torch.onnx.export(
            with_groupnorm_as_layernorm(encoder.eval()),
            (torch.rand(2, 3, height, width) * 2 - 1,),
            dynamo=True,
            opset_version=OPSET,
            input_names=["images"],
            output_names=["features"],
            dynamic_shapes=({0: views},),
        ).save(str(path))
    onnx.save(_with_layernorm_scales_from_shape(onnx.load(str(path))), str(path))


def _with_layernorm_scales_from_shape(model: onnx.ModelProto) -> onnx.ModelProto:
    """The graph with every LayerNormalization's Scale made at load time by a ConstantOfShape node. The exporter
    writes GroupNormAsLayerNorm's unit scale as ones of the normalised size (up to 330k floats per layer), which
    would only weigh down the file; onnxruntime's LayerNormalization is fast only with a Scale of the full
    normalised size, so the ones are made, not broadcast. Nodes and initializers left unused are dropped."""
    graph = model.graph
    initializers = {i.name: i for i in graph.initializer}
    made: dict[int, str] = {}
    shape_nodes = []
    for node in graph.node:
        if node.op_type != "LayerNormalization" or node.input[1] not in initializers:
            continue
        size = int(np.prod(initializers[node.input[1]].dims))
        if size not in made:
            made[size] = f"layernorm_unit_scale_{size}"
            shape = onnx.numpy_helper.from_array(np.array([size], np.int64), f"{made[size]}_shape")
            graph.initializer.append(shape)
            shape_nodes.append(
                onnx.helper.make_node(
                    "ConstantOfShape",
                    [shape.name],
                    [made[size]],
                    value=onnx.numpy_helper.from_array(np.ones(1, np.float32)),
                )
            )
        node.input[1] = made[size]
    for node in reversed(shape_nodes):
        graph.node.insert(0, node)
    inputs = [i.name for i in graph.input]
    outputs = [o.name for o in graph.output]
    return onnx.utils.Extractor(model).extract_model(inputs, outputs)


def example_inputs(net: OccupancyNet, views: int = 2) -> tuple[torch.Tensor, ...]:
    cfg = net.config
    images = torch.rand(views, 3, cfg.image_height, cfg.image_width)
    features = net.encoder(net.normalize(images))
    projection = torch.eye(3, 4).repeat(views, 1, 1)
    size = torch.tensor([[cfg.image_width, cfg.image_height]] * views, dtype=torch.float32)
    return features, images, projection, size


# Only the U-Net's graph: int8 made it 1.7-1.8x faster in onnxruntime, the encoder's not at all (its GroupNorms
# between convolutions make every layer quantise and dequantise a full-resolution activation); docs/engine.md,
# "Fast paths"; the timings in docs/history.md.
INT8_FILES = {"volume.onnx": "volume.int8.onnx"}


class _Calibration:
    """onnxruntime's CalibrationDataReader over a list of input dicts."""

    def __init__(self, feeds: list[dict]):
        self.feeds = iter(feeds)

    def get_next(self) -> dict | None:
        return next(self.feeds, None)


CONVOLUTIONS = ("Conv", "ConvTranspose")


def last_convolutions(graph_file: Path) -> list[str]:
    """Names of the convolutions of an onnx graph after which no other convolution runs (the U-Net's head, 16 -> 8
    channels, then only the crop to the workspace: its int8 kernel took 9-13 ms in onnxruntime, its fp32 one 4-6).
    The graph's nodes are in topological order, as onnx requires."""
    reaching_a_convolution: set[str] = set()  # tensors from which a later convolution is reached
    last = []
    for node in reversed(onnx.load(str(graph_file)).graph.node):
        downstream = bool(reaching_a_convolution & set(node.output))
        is_convolution = node.op_type in CONVOLUTIONS
        if is_convolution and not downstream:
            last.append(node.name)
        if is_convolution or downstream:
            reaching_a_convolution.update(node.input)
    return last


def quantize_int8(out: Path, net: OccupancyNet, data: str | Path, scenes: int) -> dict:
    """Write the int8 copies of INT8_FILES next to the fp32 files of `out`: static int8 quantisation (QDQ;
    per-channel int8 weights, uint8 activations with min/max ranges) of every Conv and ConvTranspose but the last
    (`last_convolutions`), calibrated on the first `scenes` training scenes of dataset `data` under each of the
    three evaluation source settings. The cost-volume sampling and aggregation stay fp32. Returns the manifest's
    description.
    """
    import onnxruntime as ort
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from occupancy.data import EVAL_SOURCE_SETTINGS, DataError, SettingUnavailable, load_dataset, setting_cameras
    from occupancy.model.network import prepare_views

    cfg = net.config
    feeds = {name: [] for name in INT8_FILES}
    encoder = ort.InferenceSession(str(out / "encoder.onnx"), providers=["CPUExecutionProvider"])
    calibration_scenes = load_dataset(data, "train", limit=scenes)
    source_sets = 0
    for scene in calibration_scenes:
        for setting in EVAL_SOURCE_SETTINGS:
            try:
                names = setting_cameras(scene, setting)
            except SettingUnavailable:  # e.g. a rig without a right eye: the other settings calibrate
                continue
            cameras, images = [scene.camera(n) for n in names], [scene.rgb(n) for n in names]
            sv = prepare_views(cameras, images, cfg.image_width, cfg.image_height, net.grid)  # as the engine serves
            normalised = net.normalize(sv.images).numpy()
            sample = {
                "encoder.onnx": {"images": normalised},
                "volume.onnx": {
                    "features": encoder.run(None, {"images": normalised})[0],
                    "images": sv.images.numpy(),
                    "projection": sv.projection.numpy(),
                    "image_size": sv.image_size.numpy(),
                },
            }
            for name in INT8_FILES:
                feeds[name].append(sample[name])
            source_sets += 1
    if not source_sets:
        raise DataError(
            data, f"no training scene with the cameras of {', '.join(EVAL_SOURCE_SETTINGS)} to calibrate int8"
        )
    for fp32_name, int8_name in INT8_FILES.items():
        prepared = out / f"{int8_name}.prepared"
        quant_pre_process(str(out / fp32_name), str(prepared), skip_symbolic_shape=True)
        kept_fp32 = last_convolutions(prepared)
        quantize_static(
            str(prepared),
            str(out / int8_name),
            _Calibration(feeds[fp32_name]),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            op_types_to_quantize=list(CONVOLUTIONS),
            nodes_to_exclude=kept_fp32,
            calibrate_method=CalibrationMethod.MinMax,
        )
        prepared.unlink()
    return {
        "files": dict(INT8_FILES),
        "method": "onnxruntime static QDQ: per-channel int8 weights, uint8 activations (min/max calibration), "
        "Conv and ConvTranspose only, less the last (the U-Net's head); the graphs not listed stay fp32",
        "calibration": {
            "split": "train",
            "scenes": len(calibration_scenes),
            "settings": list(EVAL_SOURCE_SETTINGS),
            "source_sets": source_sets,
        },
    }


def export_model(
    model_path: str | Path,
    out: str | Path,
    eval_results: str | Path | None = None,
    version: str | None = None,
    int8_calibration: str | Path | None = None,
    calibration_scenes: int = 8,
    int8_eval_results: str | Path | None = None,
    scene_views: int | None = None,
) -> Path:
    """Write the serving folder for the checkpoint at `model_path` into `out`; returns the manifest path.

    `version` overrides the version of the training config (a release number given at export).
    `int8_calibration`: a dataset folder whose training scenes calibrate an int8 copy of the U-Net's ONNX file
    (`quantize_int8`); `int8_eval_results` is the eval JSON of the folder served with them
    (`occupancy eval --served DIR --onnx-precision int8`). `scene_views`: the most views the engine builds a
    scene from (1..max_views; default: the most a training step gave the network, `data.trained_view_count`)."""
    import onnxruntime

    out = Path(out)
    net, ckpt = load_checkpoint(model_path)
    cfg = net.config
    if scene_views is not None and not 1 <= scene_views <= cfg.max_views:
        raise ValueError(f"scene_views: must be in 1..{cfg.max_views} (the model's max_views), got {scene_views}")
    out.mkdir(parents=True, exist_ok=True)
    views = torch.export.Dim("views", min=1, max=cfg.max_views)  # the most views the cost volume takes
    with torch.no_grad():
        features, images, projection, size = example_inputs(net)
        export_encoder(net.encoder, out / "encoder.onnx", cfg.image_height, cfg.image_width, cfg.max_views)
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
    (out / DENSITY_HEAD_FILE).unlink(missing_ok=True)  # a head distilled from an earlier export's network
    int8 = quantize_int8(out, net, int8_calibration, calibration_scenes) if int8_calibration else None
    if int8 is None:
        for name in INT8_FILES.values():
            (out / name).unlink(missing_ok=True)  # stale copies of an earlier export would not match
    elif int8_eval_results:
        int8["eval"] = json_safe(json.loads(Path(int8_eval_results).read_text()))
    train_cfg = ckpt.get("config", {})
    if scene_views is None and "train" in train_cfg:
        scene_views = trained_view_count(train_cfg["train"], cfg.max_views)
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
        "max_views": cfg.max_views,
        **({"scene_views": scene_views} if scene_views is not None else {}),
        "opset": OPSET,
        "torch_version": torch.__version__,
        "onnxruntime_version": onnxruntime.__version__,
        "training": {
            "steps": ckpt.get("step"),
            "precision": ckpt.get("precision"),
            "train_scenes": ckpt.get("train_scene_count"),
        },
        "eval": json_safe(json.loads(Path(eval_results).read_text())) if eval_results else None,
        "int8": int8,
        "files": {
            name: file_entry(out / name)
            for name in (*MODEL_FILES, CHECKPOINT_FILE, CONFIG_FILE, *(int8["files"].values() if int8 else ()))
        },
    }
    path = out / "manifest.json"
    path.write_text(json.dumps(manifest, indent=2, allow_nan=False) + "\n")
    return path
