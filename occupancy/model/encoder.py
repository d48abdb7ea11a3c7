"""2-D feature encoder: 9 conv layers, two stride-2 stages, 32 channels at H/4 x W/4."""

from __future__ import annotations

import torch
from torch import nn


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
