"""World-frame cost volume: project every voxel centre into every source view and aggregate across views."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from occupancy.camera import in_image_mask, pixels_to_grid_sample, project_points_torch


def cost_volume_channels(feature_channels: int) -> int:
    """mean and variance of (features + RGB), plus 'seen by any view' and 'view count / max_views'."""
    return 2 * (feature_channels + 3) + 2


def masked_mean_var(samples: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-view samples (V, C, N) and visibility mask (V, N) float -> masked mean (C, N), variance (C, N) and view
    count (N,), with sums and counts (two-pass variance, no torch.var): any V >= 1, invariant to view order.
    Mean and variance are 0 where no view sees the point."""
    m = mask.unsqueeze(1)
    count = mask.sum(0)
    denom = count.clamp(min=1.0)
    mean = (samples * m).sum(0) / denom
    centred = (samples - mean.unsqueeze(0)) * m
    return mean, (centred * centred).sum(0) / denom, count


def sample_views(
    points_world: torch.Tensor,
    maps: list[torch.Tensor],
    projection: torch.Tensor,
    image_size: torch.Tensor,
    taps_px: list[tuple[float, float]] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points (N, 3) into V views and sample each view's maps there bilinearly (half-pixel rule,
    zeros outside) -> samples (V, sum of the maps' channels, N) and the visibility mask (V, N) float.

    maps: (V, C_k, h_k, w_k) per map, any resolution (the grid is normalised); projection (V, 3, 4) in pixels of the
    (W, H) images of image_size (V, 2). With taps_px, K pixel offsets (du, dv) from each projection: every map is
    sampled at each, samples (V, sum C_k * K, N) channel-major; the mask stays the projection's own.
    """
    uv, z = project_points_torch(points_world, projection)
    if taps_px is None:
        grid = pixels_to_grid_sample(uv, image_size).unsqueeze(1)  # (V, 1, N, 2)
    else:
        taps = torch.tensor(taps_px, dtype=uv.dtype, device=uv.device)
        tap_uv = (uv.unsqueeze(1) + taps[:, None, :]).flatten(1, 2)  # (V, K N, 2)
        grid = pixels_to_grid_sample(tap_uv, image_size).view(len(uv), len(taps), -1, 2)
    sampled = [F.grid_sample(m, grid, mode="bilinear", padding_mode="zeros", align_corners=False) for m in maps]
    samples = torch.cat(sampled, dim=1).flatten(1, 2)
    return samples, in_image_mask(uv, z, image_size).to(samples.dtype)


def point_colour_taps(patch_px: float) -> list[tuple[float, float]]:
    """Pixel offsets (du, dv) at which `point_colour_stats` reads each view: the point's own projection, and with
    patch_px > 0 also the four pixels patch_px away along u and v (a cross, as a small photo-consistency patch)."""
    if not patch_px >= 0:
        raise ValueError(f"point_colour_patch_px must be >= 0 pixels, got {patch_px}")
    if patch_px == 0:
        return [(0.0, 0.0)]
    r = float(patch_px)
    return [(0.0, 0.0), (r, 0.0), (-r, 0.0), (0.0, r), (0.0, -r)]


def point_colour_names(patch_px: float = 0.0, view_share: bool = False) -> list[str]:
    """Names of `point_colour_stats`' columns, in order: the mean of each RGB channel at each tap of
    `point_colour_taps(patch_px)` (channel-major), then their variances, then the view share."""
    taps = point_colour_taps(patch_px)
    names = [f"{stat}_{c}_at_{du:g}_{dv:g}" for stat in ("mean", "var") for c in "rgb" for du, dv in taps]
    return names + (["view_share"] if view_share else [])


def point_colour_channels(patch_px: float = 0.0, view_share: bool = False) -> int:
    """Width of `point_colour_stats`: masked mean and variance of RGB at every tap, plus the share of seeing views."""
    return len(point_colour_names(patch_px, view_share))


def point_colour_stats(
    points_world: torch.Tensor,
    images: torch.Tensor,
    projection: torch.Tensor,
    image_size: torch.Tensor,
    patch_px: float = 0.0,
    share_of_views: int = 0,
) -> torch.Tensor:
    """Masked mean and variance of the source views' RGB at world points (N, 3) -> (N, point_colour_channels), as
    MVSNeRF's renderer reads the source colours at each sample: photo-consistency at the point itself, finer than
    the cost volume.

    images (V, 3, H, W) in [0, 1], projection (V, 3, 4) in pixels of those images, image_size (V, 2) as (W, H).
    Columns as `point_colour_names(patch_px, share_of_views > 0)`: the mean of each channel at each tap (3K), their
    variances (3K), and with share_of_views > 0 the count of views that see the point / share_of_views, which tells
    a consistent point (variance 0) from one that a single view sees (variance 0 too). A view sees a point where
    its own projection lies in the image; taps off the image read 0.
    """
    taps = point_colour_taps(patch_px)
    samples, mask = sample_views(points_world, [images], projection, image_size, taps if len(taps) > 1 else None)
    mean, var, count = masked_mean_var(samples, mask)
    columns = [mean, var] + ([(count / share_of_views).unsqueeze(0)] if share_of_views > 0 else [])
    return torch.cat(columns, dim=0).t()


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

    def forward(
        self, features: torch.Tensor, images: torch.Tensor, projection: torch.Tensor, image_size: torch.Tensor
    ) -> torch.Tensor:
        """features (V, C, h, w), images (V, 3, H, W) in [0, 1], projection (V, 3, 4) in pixels of the (W, H)
        images, image_size (V, 2) as (W, H) -> cost volume (1, 2(C+3)+2, nx, ny, nz)."""
        samples, mask = sample_views(self.centers_world, [features, images], projection, image_size)
        mean, var, count = masked_mean_var(samples, mask)
        seen = (count > 0).to(mean.dtype)
        volume = torch.cat([mean * seen, var, seen.unsqueeze(0), (count / self.max_views).unsqueeze(0)], dim=0)
        return volume.reshape(1, -1, *self.grid_shape)
