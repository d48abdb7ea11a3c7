"""World-frame cost volume: project every voxel centre into every source view and aggregate across views."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from occupancy.camera import in_image_mask, pixels_to_grid_sample, project_points_torch


def cost_volume_channels(feature_channels: int) -> int:
    """mean and variance of (features + RGB), plus 'seen by any view' and 'view count / max_views'."""
    return 2 * (feature_channels + 3) + 2


class CostVolume(nn.Module):
    """Aggregates V source views at the voxel centres of a fixed world grid.

    Written with masked sums and counts (two-pass variance, no torch.var), so any V >= 1 runs with the same
    weights, the graph exports to ONNX with a dynamic view count, and the result is invariant to view order.
    """

    def __init__(self, centers_world: torch.Tensor, grid_shape: tuple[int, int, int], max_views: int):
        super().__init__()
        self.register_buffer("centers_world", centers_world.float(), persistent=False)
        self.grid_shape = tuple(grid_shape)
        self.max_views = max_views

    def sample_views(
        self, features: torch.Tensor, images: torch.Tensor, projection: torch.Tensor, image_size: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-view samples (V, C + 3, N) at the voxel centres and the visibility mask (V, N) float."""
        uv, z = project_points_torch(self.centers_world, projection)
        grid = pixels_to_grid_sample(uv, image_size).unsqueeze(1)  # (V, 1, N, 2)
        f = F.grid_sample(features, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        c = F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        samples = torch.cat([f, c], dim=1).squeeze(2)
        mask = in_image_mask(uv, z, image_size).to(samples.dtype)
        return samples, mask

    def forward(
        self, features: torch.Tensor, images: torch.Tensor, projection: torch.Tensor, image_size: torch.Tensor
    ) -> torch.Tensor:
        """features (V, C, h, w), images (V, 3, H, W) in [0, 1], projection (V, 3, 4) in pixels of the (W, H)
        images, image_size (V, 2) as (W, H) -> cost volume (1, 2(C+3)+2, nx, ny, nz)."""
        samples, mask = self.sample_views(features, images, projection, image_size)
        m = mask.unsqueeze(1)
        count = mask.sum(0)  # (N,)
        denom = count.clamp(min=1.0)
        mean = (samples * m).sum(0) / denom
        centred = (samples - mean.unsqueeze(0)) * m
        var = (centred * centred).sum(0) / denom
        seen = (count > 0).to(mean.dtype)
        volume = torch.cat([mean * seen, var, seen.unsqueeze(0), (count / self.max_views).unsqueeze(0)], dim=0)
        return volume.reshape(1, -1, *self.grid_shape)
