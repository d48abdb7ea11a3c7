"""Experiment configs: JSON files with an optional `base` file whose keys they override (deep merge)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

CONFIG_DIR = Path(__file__).parent / "configs"


class ConfigError(ValueError):
    """A config value (or the command-line option that overrides it) that cannot be used; the message names it."""


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(path_or_name: str | Path) -> dict:
    """Load a config by path or by shipped name ("cpu", "paper", "tiny"), resolving `base` chains."""
    path = Path(path_or_name)
    if not path.exists():
        path = CONFIG_DIR / f"{path_or_name}.json"
    cfg = json.loads(path.read_text())
    base = cfg.pop("base", None)
    if base:
        cfg = _merge(load_config(path.parent / base), cfg)
    return cfg


@dataclass(frozen=True)
class ModelConfig:
    """The network's hyper-parameters (sizes in pixels, metres)."""

    bounds_min: tuple[float, float, float]
    bounds_max: tuple[float, float, float]
    image_width: int
    image_height: int
    image_mean: tuple[float, float, float]
    image_std: tuple[float, float, float]
    feature_channels: int
    volume_channels: int
    unet_channels: tuple[int, int, int, int]
    mlp_width: int
    max_views: int
    cost_volume_voxel_size: float
    sample_spacing: float
    point_colours: bool = False  # the renderer also reads the source colours' mean and variance at every point
    point_colour_patch_px: float = 0.0  # > 0: also at the four pixels this far along u and v (a 5-tap cross)
    point_colour_view_share: bool = False  # also the share of the max_views source views that see the point

    @classmethod
    def from_config(cls, cfg: dict) -> ModelConfig:
        m = {k: v for k, v in cfg["model"].items() if not k.startswith("_")}
        ws = cfg["workspace"]
        return cls(
            bounds_min=tuple(ws["bounds_min"]),
            bounds_max=tuple(ws["bounds_max"]),
            image_mean=tuple(m.pop("image_mean")),
            image_std=tuple(m.pop("image_std")),
            unet_channels=tuple(m.pop("unet_channels")),
            **m,
        )

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        """The inverse of `to_dict` (a checkpoint's or manifest's `model_config`)."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}
