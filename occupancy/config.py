"""Typed configuration: the training configs (`occupancy/configs/*.json`) and the model config of checkpoints and
manifests, as frozen pydantic models that reject unknown keys.

A training config is a JSON object with `name`, `version`, `description`, and the sections `workspace`, `model`
and `train`; the description of each field below says what its key means. A config may name a `base` file (a
path relative to its own folder) whose keys it overrides, section by section. Every file of such a chain is a
complete config once merged onto its base, and is validated as one: a misspelt or unknown key, a missing key, a
wrong type or an out-of-range value raises `ConfigError`, naming the file, the key path and the problem.
"""

from __future__ import annotations

import json
import math
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Literal, Self, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from occupancy.precision import PRECISIONS
from occupancy_client.protocol import closest_name

CONFIG_DIR = Path(__file__).parent / "configs"
DEPTH_LABEL_SOURCES = ("target", "fused")  # train.depth_labels: occupancy.train's depth_labels or fused_depth_labels
SOURCE_POOLS = ("eyes", "any")  # train.source_pool: eye views only, or any camera's colour image
DEVICES = ("auto", "cpu", "cuda")
M = TypeVar("M", bound=BaseModel)


class ConfigError(ValueError):
    """A config file or value that cannot be used: `problems` is [(key path, problem)], the first is `key`; `path`
    names the file (or where the values came from, such as the command line; None: a value of no file)."""

    def __init__(self, path: Path | str | None, problems: list[tuple[str, str]]):
        self.path = None if path is None else str(path)
        self.problems = problems
        self.key, self.problem = problems[0]
        where = "" if self.path is None else f"{self.path}: "
        super().__init__("\n".join(f"{where}{key}: {problem}" for key, problem in problems))


# ---------------------------------------------------------------- pydantic errors as (key path, problem)


def _key_path(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif not str(part).startswith(("function-", "list[", "dict[", "constrained-", "tuple[")):
            out += f".{part}" if out else str(part)
    return out or "(top level)"


def _model_in(ann) -> type[BaseModel] | None:
    """The pydantic model inside an annotation (Optional, list, dict, Annotated unwrapped), if any."""
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    for arg in typing.get_args(ann):
        m = _model_in(arg)
        if m is not None:
            return m
    return None


def _allowed_keys(model: type[BaseModel], loc: tuple) -> list[str]:
    """The keys allowed in the mapping at `loc` (the unknown key's parent)."""
    cls: type[BaseModel] | None = model
    for part in loc:
        if isinstance(part, int) or cls is None:
            continue
        field = cls.model_fields.get(str(part))
        if field is None:
            return []
        cls = _model_in(field.annotation)
    return list(cls.model_fields) if cls is not None else []


def _problem(model: type[BaseModel], err: dict, comments: str) -> str:
    kind, loc = err["type"], err["loc"]
    if kind == "extra_forbidden":
        allowed = _allowed_keys(model, loc[:-1])
        close = closest_name(str(loc[-1]), allowed)
        hint = f"; did you mean {close!r}?" if close else ""
        return f"unknown key{hint} (allowed: {', '.join(allowed)}{comments})"
    if kind == "missing":
        return "missing key"
    msg = err["msg"].removeprefix("Value error, ")
    if kind.endswith("_type") or kind.endswith("_parsing") or kind in ("literal_error", "string_pattern_mismatch"):
        return f"wrong type or value: {msg} (got {err.get('input')!r})"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal", "too_short", "too_long"):
        return f"out of range: {msg} (got {err.get('input')!r})"
    return msg


def validate(model: type[M], data, path: Path | str, comments: str = "") -> M:
    """`model` from `data` (a JSON object), or ConfigError naming `path`, every key path and its problem.
    comments: added to the list of allowed keys of an unknown-key problem (for files whose comments are keys)."""
    if not isinstance(data, dict):
        raise ConfigError(path, [("(top level)", f"must be a JSON object, got {type(data).__name__}")])
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise ConfigError(
            path, [(_key_path(err["loc"]), _problem(model, err, comments)) for err in e.errors()]
        ) from None


def read_json(path: Path | str) -> dict:
    """The JSON of a file, or ConfigError naming it: missing, unreadable or not JSON."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(path, [("(file)", "no such file")]) from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(path, [("(file)", f"cannot be read ({e})")]) from None
    except json.JSONDecodeError as e:
        raise ConfigError(path, [("(file)", f"not valid JSON ({e})")]) from None
    except RecursionError:
        raise ConfigError(path, [("(file)", "nested too deeply to be a config or rig file")]) from None


def merge(base: dict, over: Mapping) -> dict:
    """`base` with the keys of `over`; where both hold an object, merged the same way (recursively)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


class FrozenConfig(BaseModel):
    """A typed, immutable config: unknown keys, wrong types (no strings for numbers, no floats for integers) and
    out-of-range values are errors."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    def to_dict(self) -> dict:
        """The config as JSON values (tuples as lists), as a config file or checkpoint holds it."""
        return self.model_dump(mode="json")

    def updated(self, changes: Mapping, source: Path | str = "(overrides)") -> Self:
        """A copy with `changes` (keys as in the file, objects merged as onto a base) validated again; errors name
        `source` (the file or option the changes came from)."""
        return validate(type(self), merge(self.to_dict(), changes), source)


# ---------------------------------------------------------------- value types

Count = Annotated[int, Field(ge=1)]
Fraction = Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[tuple[Finite, Finite, Finite], Field(strict=False)]  # a JSON list of 3 numbers


# ---------------------------------------------------------------- the model config


class WorkspaceConfig(FrozenConfig):
    """The workspace box in the world frame (m): the volume the model was trained on."""

    bounds_min: Vec3 = Field(description="min corner (x, y, z) of the box, m")
    bounds_max: Vec3 = Field(description="max corner (x, y, z) of the box, m; above bounds_min on every axis")

    @field_validator("bounds_max")
    @classmethod
    def _above_min(cls, v: tuple, info: ValidationInfo) -> tuple:
        lo = info.data.get("bounds_min")
        if lo is not None and any(h <= low for h, low in zip(v, lo, strict=True)):
            raise ValueError(f"must exceed bounds_min {list(lo)} on every axis, got {list(v)}")
        return v


class NetworkConfig(FrozenConfig):
    """The network's hyper-parameters: a training config's `model` section (sizes in pixels, lengths in metres)."""

    image_width: Count = Field(description="width (px) the source images are resized to for the encoder")
    image_height: Count = Field(description="height (px) the source images are resized to for the encoder")
    image_mean: Vec3 = Field(description="per-channel mean subtracted from the RGB images (in [0, 1])")
    image_std: tuple[Positive, Positive, Positive] = Field(
        strict=False, description="per-channel standard deviation the mean-free RGB images are divided by"
    )
    feature_channels: Count = Field(description="channels of the 2-D image features (model.encoder)")
    encoder_channels: tuple[Count, ...] | None = Field(
        None,
        strict=False,
        description="null: the trained FeatureEncoder; else a LightEncoder (model.encoder) of 3x3 convolutions with "
        "these output channels, then a 1x1 convolution to feature_channels (`occupancy distill --encoder`)",
    )
    encoder_strides: tuple[Literal[1, 2], ...] | None = Field(
        None,
        strict=False,
        description="with encoder_channels: each convolution's stride, 1 or 2, multiplying to 4 (features at "
        "H/4 x W/4); null without encoder_channels",
    )
    volume_channels: Count = Field(description="channels of the neural volume that the 3-D U-Net returns")
    unet_channels: tuple[Count, Count, Count, Count] = Field(
        strict=False, description="channels of the 3-D U-Net's four levels (model.unet)"
    )
    mlp_width: Count = Field(description="width of the renderer MLP's hidden layers (model.renderer)")
    max_views: Count = Field(description="the most source views the cost volume takes")
    cost_volume_voxel_size: Positive = Field(description="edge (m) of the cost volume's voxels")
    sample_spacing: Positive = Field(
        description="fixed step along rays (m); alpha has no spacing factor, so depth D depends on it: training, "
        "eval, export and the service all use this value"
    )
    point_colours: bool = Field(
        False,
        description="the renderer MLP also reads the masked mean and variance of the source views' RGB at every "
        "point (cost_volume.point_colour_stats), as MVSNeRF's renderer reads the source colours; the paper's "
        "renderer reads volume features, position and view direction only",
    )
    point_colour_patch_px: NonNegative = Field(
        0.0,
        description="with point_colours, > 0: the views' RGB also at the four pixels this far along u and v (mean "
        "and variance at each of the 5 taps: 30 values)",
    )
    point_colour_view_share: bool = Field(
        False, description="with point_colours: also the share of the max_views source views that see the point"
    )

    @model_validator(mode="after")
    def _encoder_layers(self) -> Self:
        channels, strides = self.encoder_channels, self.encoder_strides
        if (channels is None) != (strides is None):
            raise ValueError("give both encoder_channels and encoder_strides, or neither")
        if strides is not None and (len(strides) != len(channels) or math.prod(strides) != 4):
            raise ValueError(
                f"encoder_strides: needs one stride per encoder channel, multiplying to 4, got {list(strides)} "
                f"for {len(channels)} channels"
            )
        return self


class ModelConfig(WorkspaceConfig, NetworkConfig):
    """What builds a network: its workspace box and hyper-parameters, as checkpoints and manifests store them
    (`model_config`: one flat object). Files from before the point colour options load with their defaults."""

    @classmethod
    def from_config(cls, cfg: TrainingConfig) -> ModelConfig:
        """The model config of a training config: its workspace and model sections."""
        return cls(**cfg.workspace.model_dump(), **cfg.model.model_dump())

    @classmethod
    def from_dict(cls, d: dict, source: Path | str = "model_config") -> ModelConfig:
        """The inverse of `to_dict` (a checkpoint's or manifest's `model_config`); errors name `source`."""
        return validate(cls, d, source)


# ---------------------------------------------------------------- the training config


def _known_settings(shares: dict[str, float]) -> dict[str, float]:
    from occupancy.data import TRAIN_SETTINGS  # here: occupancy.data imports torch, this module does not

    unknown = sorted(set(shares) - set(TRAIN_SETTINGS))
    if unknown:
        raise ValueError(f"unknown evaluation settings {unknown} (known: {', '.join(TRAIN_SETTINGS)})")
    if sum(shares.values()) > 1.0:
        raise ValueError(f"the shares sum to {sum(shares.values()):g}, more than 1")
    return shares


class TrainOptions(FrozenConfig):
    """A training config's `train` section: schedule, loss, source views, augmentation, runtime."""

    steps: int = Field(ge=0, description="optimiser steps of the run")
    train_scenes: Count | None = Field(
        description="train on the first N train scenes only (of the joined --data list); null: all of them"
    )
    rays_per_step: Count = Field(description="rays of the target camera rendered per step")
    changed_ray_fraction: Fraction = Field(
        description="share of rays drawn from pixels where the target differs from its empty-scene image "
        "(|diff| > 8/255, dilated 5 px); the rest are uniform over the image"
    )
    lr: Positive = Field(description="Adam's learning rate, decayed on a cosine to lr * lr_final_fraction over steps")
    lr_final_fraction: Fraction = Field(description="the learning rate at the last step, as a share of lr")
    beta_weight: NonNegative = Field(description="weight of the beta term mean(alpha (1 - alpha)) (train.RenderLoss)")
    depth_weight: NonNegative = Field(
        description="weight of the depth term: binary cross-entropy of alpha against free / occupied labels from "
        "depth sensors (depth_labels). A deviation from the paper, which trains on RGB only; 0 restores its loss"
    )
    depth_labels: Literal[DEPTH_LABEL_SOURCES] = Field(
        description="where the depth term's labels come from. target: the target camera's sensor alone, free in "
        "front of its surface and occupied 3 cm behind object surfaces (train.depth_labels); fused: every RGB-D "
        "camera of the scene at once, free where any sees free space, occupied inside the visual hull of the object "
        "surfaces (train.fused_depth_labels)"
    )
    depth_occupied_weight: NonNegative = Field(
        description="weight of the occupied samples' -log(alpha) in the depth term (free samples: 1)"
    )
    termination_weight: NonNegative = Field(
        description="weight of train.termination_nll: -mean log(termination mass alpha_i T_i within "
        "termination_window_m of an object's sensor surface) over the rays that see an object; 0 leaves it out"
    )
    termination_window_m: Positive = Field(description="half-width (m) of the termination term's window")
    max_source_views: Count = Field(description="the most source views of a step; at most model.max_views")
    eval_setting_shares: Annotated[dict[str, Fraction], AfterValidator(_known_settings)] = Field(
        description="share of steps whose source views are exactly each evaluation setting "
        "(data.TRAIN_SETTINGS: left_mid, stereo_mid, left_lmr, left_n1..left_n8, static_only; static_only's "
        "target is a head RGB-D camera), summing to at most 1; the other steps draw 1..max_source_views views from "
        "source_pool (train.TrainSampler)"
    )
    served_views: Annotated[int, Field(ge=0)] = Field(
        description="a step with more source views than this keeps those the engine would build a scene from, the "
        "served_views spread out the most around the model's workspace centre (camera.most_spread_views, as the "
        "engine; set it to the served model's manifest scene_views); 0: every view"
    )
    source_pool: Literal[SOURCE_POOLS] = Field(
        description="where the steps outside eval_setting_shares draw their source views: eyes (the eye cameras at "
        "any head pose), or any (every camera's colour image: eyes, head RGB-D colour, static colour; the target "
        "is then an RGB-D camera that is not a source)"
    )
    source_same_camera_share: Fraction = Field(
        description="with source_pool any: share of those steps that take one head camera at several head poses"
    )
    augment_pose_error_m: NonNegative = Field(
        description="calibration error: each source view's pose moved in its own frame by a translation of up to "
        "this many metres, its image unchanged (camera.pose_error); 0: exact positions"
    )
    augment_pose_error_deg: NonNegative = Field(
        description="calibration error: and by a rotation of up to this many degrees; 0: exact orientations"
    )
    anchor_weight: NonNegative = Field(
        description="weight of the anchor term on the steps of --anchor datasets whose sources are one of the "
        "--init model's own settings (data.EVAL_SOURCE_SETTINGS: left_mid, stereo_mid, left_lmr) at exact poses: "
        "binary cross-entropy of alpha against the --init model's alpha at the same samples (train.RenderLoss), so "
        "that a fine-tune keeps what the --init model does on those scenes; 0: none"
    )
    anchor_pose_error: bool = Field(
        description="the anchor term also applies to those steps when their source poses have the calibration "
        "error; the --init model then sees the exact poses, so the fine-tune learns its answer from the perturbed "
        "ones"
    )
    augment_pose_error_share: Fraction = Field(
        description="share of steps whose source poses get the calibration error; the others keep exact poses"
    )
    augment_mirror_probability: Fraction = Field(
        description="per step, the scene is mirrored in y = 0 with this probability, images flipped left-right "
        "(train.Augmentation)"
    )
    augment_shift_m: NonNegative = Field(description="per step, the scene is shifted in x and y by up to this (m)")
    augment_colour_gain: Annotated[float, Field(ge=0.0, lt=1.0)] = Field(
        description="per step, every image's RGB is scaled by factors in 1 +- this"
    )
    augment_yaw_deg: Annotated[float, Field(ge=0.0, le=180.0)] = Field(
        description="per step, the scene is turned about the z axis by up to this (deg); 0: not at all"
    )
    augment_source_scale_min: Annotated[float, Field(gt=0.0, le=1.0)] = Field(
        description="per step, the source images are shrunk by a factor drawn from [this, 1] and enlarged back to "
        "their size (INTER_AREA, then bilinear), as a camera with fewer pixels on the workspace would see the "
        "scene; 1: never"
    )
    ema_decay: Annotated[float, Field(ge=0.0, lt=1.0)] = Field(
        description="validation, best.pt and model.pt read an exponential moving average of the weights with this "
        "per-step decay (train.WeightAverage); 0: the trained weights themselves"
    )
    val_every: Count = Field(
        description="with --val DATASET: steps between validations; model.pt is the checkpoint with the lowest "
        "validation depth MAE"
    )
    precision: Literal[PRECISIONS] = Field(
        description="auto: bf16 autocast where the CPU has avx512_bf16 or amx_bf16 (or on CUDA), fp32 elsewhere; or "
        "fp32 / bf16"
    )
    device: Literal[DEVICES] = Field(
        description="auto: CUDA where torch sees a GPU (nccl under torchrun, one GPU per rank), else the CPU (gloo); "
        "or cpu / cuda. Batches are drawn on the CPU; validation runs on the CPU"
    )
    checkpoint_every: Count = Field(description="steps between the checkpoint.pt a run resumes from")
    log_every: Count = Field(description="steps between the lines of log.jsonl")
    seed: int = Field(ge=0, description="seed of the weights' initialisation and of the batch and ray draws")
    threads: int = Field(ge=0, description="torch intra-op threads; 0: torch's default")


class TrainingConfig(FrozenConfig):
    """A training config (`occupancy train --config`): what the run trains and how."""

    description: str = Field("", description="what this config is for (not inherited from its base)")
    name: str = Field(description="the model's name, which `occupancy export` writes into the manifest")
    version: str = Field(description="the model's version, which `occupancy export` writes into the manifest")
    workspace: WorkspaceConfig
    model: NetworkConfig
    train: TrainOptions

    @field_validator("train")
    @classmethod
    def _views_within_the_model(cls, train: TrainOptions, info: ValidationInfo) -> TrainOptions:
        model = info.data.get("model")
        if model is not None and train.max_source_views > model.max_views:
            raise ValueError(f"max_source_views {train.max_source_views} exceeds model.max_views {model.max_views}")
        if model is not None and train.served_views > model.max_views:
            raise ValueError(f"served_views {train.served_views} exceeds model.max_views {model.max_views}")
        return train


def config_path(path_or_name: str | Path) -> Path:
    """The file of a config given by path or by shipped name (a file of occupancy/configs without `.json`)."""
    path = Path(path_or_name)
    if path.exists() or path.suffix == ".json":
        return path
    shipped = CONFIG_DIR / f"{path_or_name}.json"
    if not shipped.exists():
        names = ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.json")))
        raise ConfigError(path, [("(file)", f"no such file, and not a shipped config ({names})")])
    return shipped


def load_config(path_or_name: str | Path) -> TrainingConfig:
    """A training config by path or by shipped name ("cpu", "paper", "rigs", "tiny"), merged onto its `base` chain;
    ConfigError names the file, key path and problem."""
    return _load(config_path(path_or_name), ())


def _base_path(path: Path, base: str) -> Path:
    """The file a config at `path` names as its `base`: a file relative to the config's folder, else a shipped
    config's name; ConfigError naming `path` when it is neither."""
    relative = path.parent / base
    if relative.exists():
        return relative
    shipped = CONFIG_DIR / (base if base.endswith(".json") else f"{base}.json")
    if Path(base).name == base and shipped.exists():
        return shipped
    names = ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.json")))
    raise ConfigError(
        path, [("base", f"{base!r} is neither a file next to this config nor a shipped config ({names})")]
    )


def _load(path: Path, chain: tuple[Path, ...]) -> TrainingConfig:
    if path.resolve() in chain:
        raise ConfigError(chain[-1], [("base", f"the base chain comes back to {path}")])
    data = read_json(path)
    if not isinstance(data, dict):
        raise ConfigError(path, [("(top level)", f"must be a JSON object, got {type(data).__name__}")])
    base = data.pop("base", None)
    if base is not None:
        if not isinstance(base, str):
            raise ConfigError(
                path, [("base", f"must be a file path relative to the config or a shipped name, got {base!r}")]
            )
        parent = _load(_base_path(path, base), (*chain, path.resolve())).to_dict()
        data = merge({**parent, "description": ""}, data)
    return validate(TrainingConfig, data, path)
