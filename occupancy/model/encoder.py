"""2-D feature encoders: the trained FeatureEncoder (9 conv layers, two stride-2 stages, 32 channels at H/4 x W/4)
and LightEncoder, its distilled student with GroupNorm only at H/4."""

from __future__ import annotations

import math

import torch
from torch import nn

from occupancy.config import NetworkConfig


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False),
        nn.GroupNorm(min(8, cout // 4), cout),
        nn.ReLU(inplace=True),
    )


class FeatureEncoder(nn.Module):
    """images (V, 3, H, W) normalised -> features (V, C, H/4, W/4).

    GroupNorm normalises per image, so training and inference behave the same (no batch statistics).
    """

    def __init__(self, out_channels: int = 32):
        super().__init__()
        self.layers = nn.Sequential(
            _conv(3, 16),
            _conv(16, 16),
            _conv(16, 32, stride=2),
            _conv(32, 32),
            _conv(32, 32),
            _conv(32, 64, stride=2),
            _conv(64, 64),
            _conv(64, 64),
            nn.Conv2d(64, out_channels, 1),
        )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.layers(images)


class LightEncoder(nn.Module):
    """A distilled student of FeatureEncoder: images (V, 3, H, W) normalised -> features (V, C, H/4, W/4).

    3x3 convolutions with ReLU, `channels[i]` out and `strides[i]` each (the strides multiply to 4), then a 1x1
    convolution to `out_channels`. The stride-2 layers come first, so the wide layers run at H/4 x W/4. Only the
    stride-1 layers there have GroupNorm: it carries the per-image statistics the teacher's features depend on, at
    a sixteenth of its cost at full resolution (FeatureEncoder's GroupNorms take about 40 % of its time in
    onnxruntime). The layers before stay norm-free, so onnxruntime fuses each convolution with its ReLU. Trained to
    reproduce a FeatureEncoder's features and the neural volume they give (`occupancy_export.distill`).
    """

    def __init__(self, channels: tuple[int, ...], strides: tuple[int, ...], out_channels: int = 32):
        super().__init__()
        if len(channels) != len(strides) or not channels or min(channels) < 1:
            raise ValueError(f"needs as many channels as strides, each >= 1; got {channels} and {strides}")
        if any(s not in (1, 2) for s in strides) or math.prod(strides) != 4:
            raise ValueError(f"strides must be 1 or 2 and multiply to 4 (features at H/4 x W/4), got {strides}")
        self.channels, self.strides, self.out_channels = tuple(channels), tuple(strides), out_channels
        layers: list[nn.Module] = []
        cin, scale = 3, 1
        for cout, stride in zip(channels, strides, strict=True):
            scale *= stride
            norm = [nn.GroupNorm(min(8, cout // 4) or 1, cout)] if scale == 4 and stride == 1 else []
            layers += [nn.Conv2d(cin, cout, 3, stride, 1, bias=not norm), *norm, nn.ReLU(inplace=True)]
            cin = cout
        layers.append(nn.Conv2d(cin, out_channels, 1))
        self.layers = nn.Sequential(*layers)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.layers(images)


def build_encoder(config: NetworkConfig) -> FeatureEncoder | LightEncoder:
    """The encoder a model config describes: a LightEncoder where it has encoder_channels, else a FeatureEncoder."""
    if config.encoder_channels is None:
        return FeatureEncoder(config.feature_channels)
    return LightEncoder(config.encoder_channels, config.encoder_strides, config.feature_channels)
