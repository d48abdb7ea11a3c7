"""Renderer MLP: trilinear volume features (+ the source views' colour statistics at the point, where the model has
them) + position (+ view direction for colour) -> sigma, RGB."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from occupancy.config import ModelConfig
from occupancy.grid import WorkspaceGrid
from occupancy.model.cost_volume import (
    mlp_input_rows,
    point_colour_channels,
    point_colour_names,
    point_colour_stats,
)

SIGMA_BIAS_INIT = -5.0
MIN_POINTS_PER_THREAD = 4096
INFERENCE_CHUNK = 16384  # points per MLP batch at inference: the activations stay in cache (2x faster than 131072)
FUSED_LINEAR_RELU = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")
# oneDNN's bf16 inner product needs avx512_bf16 / AMX; elsewhere it has no kernel for bf16 and raises.
FUSED_LINEAR_RELU_BF16 = FUSED_LINEAR_RELU and torch.ops.mkldnn._is_mkldnn_bf16_supported()
# fp32 batches of fewer rows than this take F.linear: oneDNN's fused kernel costs about 50 us a call more on 2 AVX2
# cores (64 rows: 77 against 198 us for the 3-layer head), and is faster from about 4,096 rows (16,384: 1.2 against
# 3.8 ms)
FUSED_MIN_ROWS_FP32 = 2049


def thread_batches(volume: torch.Tensor) -> torch.Tensor:
    """volume (1, C, D, H, W) -> one contiguous copy per torch thread (T, C, D, H, W), for `sample_points`:
    grid_sample on the CPU parallelises over the batch only, and reads a contiguous batch faster than an expanded
    one. On CUDA, the volume itself."""
    threads = 1 if volume.is_cuda else torch.get_num_threads()
    return volume if threads == 1 else volume.expand(threads, -1, -1, -1, -1).contiguous()


def sample_points(volume: torch.Tensor, zyx: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """Values (P, C) of a volume at points zyx (P, 3) in grid_sample's [-1, 1] coordinates (border padding,
    align_corners=False).

    volume: (1, C, D, H, W), or (T, C, D, H, W) from `thread_batches`: the points are then split into T batches,
    one per thread. A (1, ...) volume with many points is split the same way, copied per call.
    """
    n, c = zyx.shape[0], volume.shape[1]
    if volume.shape[0] == 1 and n >= 2 * MIN_POINTS_PER_THREAD:
        volume = thread_batches(volume)
    parts = volume.shape[0]
    per = -(-n // parts)
    g = zyx if per * parts == n else F.pad(zyx, (0, 0, 0, per * parts - n))
    out = F.grid_sample(volume, g.view(parts, per, 1, 1, 3), mode=mode, padding_mode="border", align_corners=False)
    if parts == 1:
        return out.view(c, n).t()
    return out.view(parts, c, per).permute(0, 2, 1).reshape(parts * per, c)[:n]


class RendererMLP(nn.Module):
    """Six 128-wide layers: five trunk layers on (point features, position) and a colour layer on
    (trunk, view direction); density comes from the trunk only, so occupancy does not depend on the view.

    Point features are the volume's channels plus `point_channels` more (the source colour statistics, or none).
    """

    def __init__(self, volume_channels: int = 8, width: int = 128, point_channels: int = 0):
        super().__init__()
        self.in_channels = volume_channels + point_channels + 3
        layers: list[nn.Module] = [nn.Linear(self.in_channels, width), nn.ReLU(inplace=True)]
        for _ in range(4):
            layers += [nn.Linear(width, width), nn.ReLU(inplace=True)]
        self.trunk = nn.Sequential(*layers)
        self.sigma = nn.Linear(width, 1)
        self.color = nn.Sequential(nn.Linear(width + 3, width), nn.ReLU(inplace=True), nn.Linear(width, 3))
        nn.init.constant_(self.sigma.bias, SIGMA_BIAS_INIT)

    def trunk_features(self, features: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        return self.trunk(torch.cat([features, position], dim=-1))

    @torch.no_grad()
    def scale_density_logit(self, factor: float) -> None:
        """In place: sigma = softplus(factor * s) for the density head's output s. alpha >= 0.5 exactly where
        s >= 0, so the occupied set at 0.5 stays; factor > 1 moves every other alpha away from 0.5 (faint alpha
        fainter, strong alpha stronger), factor < 1 towards it. Used by scripts/density_logit_scale.py."""
        if not (math.isfinite(factor) and factor > 0):
            raise ValueError(f"density logit scale must be a positive finite number, got {factor}")
        self.sigma.weight.mul_(factor)
        self.sigma.bias.mul_(factor)

    def density_logit(self, features: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        """features (N, in_channels - 3), position (N, 3) in [-1, 1] -> density logit s (N,), sigma = softplus(s)."""
        return self.sigma(self.trunk_features(features, position)).squeeze(-1)

    def density(self, features: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        """features (N, in_channels - 3), position (N, 3) in [-1, 1] -> sigma (N,) >= 0."""
        return F.softplus(self.density_logit(features, position).float())

    def forward(
        self, features: torch.Tensor, position: torch.Tensor, view_dir: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """features (N, in_channels - 3), position (N, 3) in [-1, 1], view_dir (N, 3) unit -> sigma (N,), rgb (N, 3)
        in [0, 1]."""
        h = self.trunk_features(features, position)
        return F.softplus(self.sigma(h).squeeze(-1).float()), self.colour(h, view_dir)

    def colour(self, trunk: torch.Tensor, view_dir: torch.Tensor) -> torch.Tensor:
        """rgb (N, 3) in [0, 1] from trunk features (N, width) and unit view directions (N, 3)."""
        return torch.sigmoid(self.color(torch.cat([trunk, view_dir.to(trunk.dtype)], dim=-1)).float())


class DensityMLP(nn.Module):
    """A narrower density head on RendererMLP's inputs: `layers` trunk layers of `width` channels and the density
    logit, distilled from a trained RendererMLP's density (`occupancy_export.distill`). A model folder with one
    (density.pt) answers every occupancy, depth and query with it; the colour still comes from the full MLP."""

    def __init__(self, in_channels: int, width: int, layers: int):
        super().__init__()
        if width < 1 or layers < 1:
            raise ValueError(f"a density head needs width >= 1 and layers >= 1, got {width} and {layers}")
        self.in_channels, self.width, self.layers = in_channels, width, layers
        dims = [in_channels] + [width] * layers
        trunk: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            trunk += [nn.Linear(a, b), nn.ReLU(inplace=True)]
        self.trunk = nn.Sequential(*trunk)
        self.sigma = nn.Linear(width, 1)

    def density_logit(self, features: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        """features (N, in_channels - 3), position (N, 3) in [-1, 1] -> the density logit s (N,)."""
        return self.sigma(self.trunk(torch.cat([features, position], dim=-1))).squeeze(-1)

    def density(self, features: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        """features (N, in_channels - 3), position (N, 3) in [-1, 1] -> sigma (N,) >= 0."""
        return F.softplus(self.density_logit(features, position).float())


def padded_rows(n: int) -> int:
    """The row count a batch of n MLP points is padded to: the next power of two up to 1024, else the next multiple
    of 1024, so that at most 26 sizes occur below INFERENCE_CHUNK."""
    return 1 << max(n - 1, 0).bit_length() if n <= 1024 else -(-n // 1024) * 1024


def linear_relu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """relu(x weight^T + bias) without autograd: one oneDNN kernel on the CPU where this torch build and CPU have it
    for x's dtype (the kernel torch's own compiler emits) and, in fp32, x has FUSED_MIN_ROWS_FP32 rows or more; else
    F.linear + in-place ReLU. Same numbers either way."""
    bf16 = x.dtype == torch.bfloat16
    fused = FUSED_LINEAR_RELU_BF16 if bf16 else FUSED_LINEAR_RELU and len(x) >= FUSED_MIN_ROWS_FP32
    if fused and x.device.type == "cpu":
        return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "relu", [], "")
    return F.linear(x, weight, bias).relu_()


class NeuralField(nn.Module):
    """The renderer MLP plus the geometry of the neural volume it reads (no learnable state besides the MLP).

    Used by the training network and, loaded from renderer.pt, by the serving engine. With `point_colours` the MLP
    also reads `point_colour_stats` of the source views at every point (at the taps of `point_colour_patch_px`, and
    with the share of views that see it out of `point_colour_share_of` where that is > 0), so every call needs those
    `views` (an object with images (V, 3, H, W), projection (V, 3, 4) and image_size (V, 2), as
    `network.SourceViews`).
    """

    def __init__(
        self,
        origin: tuple[float, float, float],
        extent: tuple[float, float, float],
        volume_channels: int = 8,
        width: int = 128,
        point_colours: bool = False,
        point_colour_patch_px: float = 0.0,
        point_colour_share_of: int = 0,
    ):
        super().__init__()
        self.point_colours = point_colours
        self.point_colour_patch_px = point_colour_patch_px
        self.point_colour_share_of = point_colour_share_of
        point_channels = point_colour_channels(point_colour_patch_px, point_colour_share_of > 0) if point_colours else 0
        self.mlp = RendererMLP(volume_channels, width, point_channels)
        self.density_head: DensityMLP | None = None  # set by `use_density_head`; not in training checkpoints
        self.register_buffer("volume_origin", torch.tensor(origin, dtype=torch.float32), persistent=False)
        self.register_buffer("volume_extent", torch.tensor(extent, dtype=torch.float32), persistent=False)

    @classmethod
    def from_config(cls, config: ModelConfig) -> NeuralField:
        """The field of a model config: its volume spans the cost volume's grid over the workspace."""
        grid = WorkspaceGrid(config.bounds_min, config.bounds_max, config.cost_volume_voxel_size)
        return cls(
            tuple(grid.origin),
            tuple(float(e) for e in np.asarray(grid.shape) * grid.voxel_size),
            config.volume_channels,
            config.mlp_width,
            config.point_colours,
            config.point_colour_patch_px,
            config.max_views if config.point_colour_view_share else 0,
        )

    def use_density_head(self, head: DensityMLP) -> None:
        """Answer density (and the alpha of rendered colour) with `head` instead of the MLP's own density layers."""
        if head.in_channels != self.mlp.in_channels:
            raise ValueError(f"the density head reads {head.in_channels} inputs, the MLP {self.mlp.in_channels}")
        self.density_head = head

    @property
    def density_mlp(self) -> RendererMLP | DensityMLP:
        """What answers density: the density head where the field has one, else the renderer MLP."""
        return self.mlp if self.density_head is None else self.density_head

    @staticmethod
    def mlp_input_names(config: ModelConfig) -> list[str]:
        """Names of the MLP's input columns for a model config, in order: volume channels, the point colour
        statistics (`point_colour_stats`' columns), the normalised position."""
        names = [f"volume_{i}" for i in range(config.volume_channels)]
        if config.point_colours:
            names += point_colour_names(config.point_colour_patch_px, config.point_colour_view_share)
        return names + ["x", "y", "z"]

    def normalized_position(self, points_world: torch.Tensor) -> torch.Tensor:
        """World points (N, 3) -> [-1, 1] over the volume's extent (align_corners=False convention)."""
        return (points_world - self.volume_origin) / self.volume_extent * 2.0 - 1.0

    @staticmethod
    def sample_volume(volume: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        """Trilinear features (N, C) of volume (1, C, nx, ny, nz) at normalised positions (N, 3).

        The volume's axes (x, y, z) are grid_sample's (D, H, W), so the coordinates are passed as (z, y, x). In
        float32 always: under bf16 autocast (training) the volume is bf16, and bf16 positions would be rounded to
        0.4-0.8 % of the volume's extent.
        """
        return sample_points(volume.float(), position.flip(-1).float())

    def point_features(
        self, volume: torch.Tensor, position: torch.Tensor, points_world: torch.Tensor, views=None
    ) -> torch.Tensor:
        """The MLP's point features (N, in_channels - 3): trilinear volume features at normalised `position` (N, 3)
        and, with `point_colours`, the source colour statistics at `points_world` (N, 3)."""
        features = self.sample_volume(volume, position)
        if not self.point_colours:
            return features
        if views is None:
            raise ValueError("this field reads the source views' colours at every point: pass the source views")
        stats = point_colour_stats(
            points_world.float(),
            views.images,
            views.projection,
            views.image_size,
            self.point_colour_patch_px,
            self.point_colour_share_of,
        )
        return torch.cat([features, stats.to(features.dtype)], dim=-1)

    def density(self, volume: torch.Tensor, points_world: torch.Tensor, views=None) -> torch.Tensor:
        """sigma (N,) at world points (N, 3)."""
        pos = self.normalized_position(points_world)
        return self.density_mlp.density(self.point_features(volume, pos, points_world, views), pos)

    def alpha(self, volume: torch.Tensor, points_world: torch.Tensor, views=None) -> torch.Tensor:
        """Occupancy alpha = 1 - exp(-sigma) (N,) at world points (N, 3)."""
        return 1.0 - torch.exp(-self.density(volume, points_world, views))

    def radiance(self, volume: torch.Tensor, points_world: torch.Tensor, view_dirs: torch.Tensor, views=None):
        """sigma (N,), rgb (N, 3) at world points (N, 3) seen along unit directions (N, 3)."""
        pos = self.normalized_position(points_world)
        features = self.point_features(volume, pos, points_world, views)
        if self.density_head is None:
            return self.mlp(features, pos, view_dirs)
        rgb = self.mlp.colour(self.mlp.trunk_features(features, pos), view_dirs)
        return self.density_head.density(features, pos), rgb


class FrozenField:
    """Inference-only alpha of a NeuralField, the weights of what answers its density (`NeuralField.density_mlp`)
    snapshotted once in one dtype (bf16 or fp32).

    The same function as `NeuralField.alpha` (under bf16 autocast for bf16), several times faster on the CPU: the
    MLP's input rows (volume features, source colour statistics, position) come from one compiled pass
    (`cost_volume.mlp_input_rows`) instead of a dozen tensor operations, the weights are cast once instead of at every
    call, each trunk layer is one fused linear + ReLU kernel (`linear_relu`), and the points go through in
    cache-sized batches. The inputs stay fp32 until the MLP (bf16 would round the positions).
    """

    def __init__(self, field: NeuralField, dtype: torch.dtype):
        mlp = field.density_mlp
        linears = [m for m in mlp.trunk if isinstance(m, nn.Linear)]
        self.field, self.dtype = field, dtype
        self.trunk = [(m.weight.detach().to(dtype).contiguous(), m.bias.detach().to(dtype)) for m in linears]
        self.sigma = (mlp.sigma.weight.detach().to(dtype).contiguous(), mlp.sigma.bias.detach().to(dtype))
        self.n_inputs = mlp.in_channels
        self._channels_last: tuple[torch.Tensor, np.ndarray] | None = None  # the last volume and its copy

    def density(self, features: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        """features (N, C) float32, position (N, 3) in [-1, 1] -> sigma (N,) float32 >= 0."""
        return self.density_of_rows(torch.cat([features, position], dim=-1).float().numpy(), len(features))

    def density_of_rows(self, rows: np.ndarray, n: int) -> torch.Tensor:
        """sigma (n,) float32 >= 0 of the MLP's first n input rows (>= n, inputs) float32.

        The batch is padded to `padded_rows(n)` rows (zeros past `rows`): oneDNN builds a kernel for every new row
        count (about 0.4 ms per layer), and a request's MLP calls come in ever new sizes.
        """
        h = torch.from_numpy(rows)
        padded = padded_rows(n)
        h = F.pad(h[:n], (0, 0, 0, padded - n)) if len(h) < padded else h[:padded]
        h = h.to(self.dtype)
        for weight, bias in self.trunk:
            h = linear_relu(h, weight, bias)
        return F.softplus(F.linear(h, *self.sigma)[:n].squeeze(-1).float())

    def volume_channels_last(self, volume: torch.Tensor) -> np.ndarray:
        """The float32 (nx, ny, nz, C) copy of a neural volume (1, C, nx, ny, nz) that `mlp_input_rows` reads,
        made once per volume (the last one is kept; volumes are not changed in place once encoded)."""
        cached = self._channels_last
        if cached is not None and cached[0] is volume:
            return cached[1]
        xyzc = np.ascontiguousarray(volume[0].detach().float().permute(1, 2, 3, 0).numpy())
        self._channels_last = (volume, xyzc)
        return xyzc

    @torch.inference_mode()
    def alpha_at_voxels(
        self, volume: torch.Tensor, centres_world: np.ndarray, colour_columns: np.ndarray
    ) -> torch.Tensor:
        """alpha (nx * ny * nz,) float32 at the centres of every voxel of the volume, C order, where the trilinear
        lookup reads the voxel itself (up to float rounding of the centre): the input rows are the voxels' channels,
        colour_columns ((nx * ny * nz, K): the colour columns at the centres) and the normalised positions of
        centres_world (nx * ny * nz, 3) float32 (m, world), as `alpha` would build them with its lookups."""
        xyzc = self.volume_channels_last(volume)
        lo, size = self.field.volume_origin.numpy(), self.field.volume_extent.numpy()
        position = (np.asarray(centres_world, np.float32) - lo) / size * np.float32(2.0) - np.float32(1.0)
        rows = np.concatenate([xyzc.reshape(-1, xyzc.shape[-1]), colour_columns, position], axis=1, dtype=np.float32)
        if rows.shape[1] != self.n_inputs:
            raise ValueError(f"the rows have {rows.shape[1]} columns, the MLP reads {self.n_inputs}")
        out = torch.empty(len(rows), dtype=torch.float32)
        for s in range(0, len(rows), INFERENCE_CHUNK):
            chunk = rows[s : s + INFERENCE_CHUNK]
            out[s : s + len(chunk)] = 1.0 - torch.exp(-self.density_of_rows(chunk, len(chunk)))
        return out

    @torch.inference_mode()
    def alpha(self, volume: torch.Tensor, points_world: torch.Tensor, views=None) -> torch.Tensor:
        """alpha (N,) float32 at world points (N, 3) of a float32 volume (1, C, nx, ny, nz) (and the source `views`
        where the field reads their colours). CPU tensors only."""
        field = self.field
        if field.point_colours and views is None:
            raise ValueError("this field reads the source views' colours at every point: pass the source views")
        xyzc = self.volume_channels_last(volume)
        colours = (
            (views.images.detach().numpy(), views.projection.numpy(), views.image_size.numpy())
            if field.point_colours
            else ()
        )
        lo, size = field.volume_origin.numpy(), field.volume_extent.numpy()
        points = points_world.detach().float().numpy()
        n_points = len(points)
        out = torch.empty(n_points, dtype=torch.float32)
        rows = np.zeros((padded_rows(min(n_points, INFERENCE_CHUNK)), self.n_inputs), np.float32)
        for s in range(0, n_points, INFERENCE_CHUNK):
            chunk = points[s : s + INFERENCE_CHUNK]
            n = len(chunk)
            mlp_input_rows(
                chunk,
                xyzc,
                lo,
                size,
                *colours,
                patch_px=field.point_colour_patch_px,
                share_of_views=field.point_colour_share_of,
                rows=rows,
            )
            rows[n : padded_rows(n)] = 0.0
            sigma = self.density_of_rows(rows, n)
            out[s : s + n] = 1.0 - torch.exp(-sigma)
        return out
