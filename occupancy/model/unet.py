"""3-D U-Net: three strided Conv3d stages down, ConvTranspose3d stages up with skips, 8-channel output."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv3d(cin, cout, 3, stride, 1, bias=False),
        nn.GroupNorm(min(8, cout // 2), cout),
        nn.ReLU(inplace=True),
    )


def _up(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.ConvTranspose3d(cin, cout, 2, stride=2, bias=False),
        nn.GroupNorm(min(8, cout // 2), cout),
        nn.ReLU(True),
    )


class UNet3D(nn.Module):
    """cost volume (1, Cin, nx, ny, nz) -> neural volume (1, Cout, nx, ny, nz).

    The input is zero-padded to a multiple of 8 on every axis and the output cropped back.
    """

    def __init__(self, in_channels: int, out_channels: int, channels: tuple[int, int, int, int]):
        super().__init__()
        c0, c1, c2, c3 = channels
        self.stem = _block(in_channels, c0)
        self.down1 = nn.Sequential(_block(c0, c1, 2), _block(c1, c1))
        self.down2 = nn.Sequential(_block(c1, c2, 2), _block(c2, c2))
        self.down3 = nn.Sequential(_block(c2, c3, 2), _block(c3, c3))
        self.up3 = _up(c3, c2)
        self.fuse2 = _block(2 * c2, c2)
        self.up2 = _up(c2, c1)
        self.fuse1 = _block(2 * c1, c1)
        self.up1 = _up(c1, c0)
        self.fuse0 = _block(2 * c0, c0)
        self.head = nn.Conv3d(c0, out_channels, 3, 1, 1)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        nx, ny, nz = volume.shape[2:]
        pad = [(-n) % 8 for n in (nz, ny, nx)]
        x = F.pad(volume, (0, pad[0], 0, pad[1], 0, pad[2]))
        s0 = self.stem(x)
        s1 = self.down1(s0)
        s2 = self.down2(s1)
        s3 = self.down3(s2)
        y = self.fuse2(torch.cat([self.up3(s3), s2], 1))
        y = self.fuse1(torch.cat([self.up2(y), s1], 1))
        y = self.fuse0(torch.cat([self.up1(y), s0], 1))
        return self.head(y)[:, :, :nx, :ny, :nz]
