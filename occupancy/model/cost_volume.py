"""World-frame cost volume: project every voxel centre into every source view and aggregate across views."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from occupancy.camera import MIN_DEPTH_M, in_image_mask, pixels_to_grid_sample, project_points_torch
from occupancy.compiled import compiled, run_in_parts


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


BLOCK_VOXELS = 64  # voxels whose channels `_cost_volume_at` writes to the output at once, row by row


@compiled
def _bilinear_taps(
    x, y, h, w, pixel_stride, offsets, weights
):  # pragma: no cover - compiled; covered through cost_volume_numpy
    """grid_sample's bilinear rule (align_corners=False: pixel centres at integers) at (x, y) in pixel units of an
    (h, w) map whose pixel (r, c) starts at (r * w + c) * pixel_stride in a flat array: the 4 corners' offsets and
    weights, 0 for corners outside the map (which read 0)."""
    x0f, y0f = np.floor(x), np.floor(y)
    x0, y0 = int(x0f), int(y0f)
    fx, fy = x - x0f, y - y0f
    one = np.float32(1.0)
    for k in range(4):
        dx, dy = k & 1, k >> 1
        xx, yy = x0 + dx, y0 + dy
        inside = 0 <= xx < w and 0 <= yy < h
        offsets[k] = (yy * w + xx) * pixel_stride if inside else 0
        weights[k] = ((fx if dx else one - fx) * (fy if dy else one - fy)) if inside else np.float32(0.0)


@compiled
def _project(p, x, y, z):  # pragma: no cover - compiled; covered through cost_volume_numpy and mlp_input_rows
    """(x_s, y_s, z) of world point (x, y, z) under P (3, 4): one multiply-add per column, project_points_torch's
    order of sums; the pixel is (x_s / z, y_s / z)."""
    return (
        p[0, 3] + p[0, 0] * x + p[0, 1] * y + p[0, 2] * z,
        p[1, 3] + p[1, 0] * x + p[1, 1] * y + p[1, 2] * z,
        p[2, 3] + p[2, 0] * x + p[2, 1] * y + p[2, 2] * z,
    )


@compiled
def _tap_sum(values, offsets, weights, channel):  # pragma: no cover - compiled; covered through its callers
    """The bilinear value of channel `channel` of a flat map at the 4 corners `_bilinear_taps` gave (offsets of
    each corner's first channel)."""
    return (
        weights[0] * values[offsets[0] + channel]
        + weights[1] * values[offsets[1] + channel]
        + weights[2] * values[offsets[2] + channel]
        + weights[3] * values[offsets[3] + channel]
    )


@compiled
def _cost_volume_at(
    indices, centers, features, feature_hw, images, image_hw, projection, image_size, max_views, min_depth, out
):  # pragma: no cover - compiled; covered through cost_volume_numpy
    """CostVolume.forward at the voxels `indices` (a run of consecutive indices), in float32: out[:, i] for each
    voxel i of centers (N, 3), written a block of voxels at a time (views that do not see a voxel add nothing to
    its sums, as their zero mask does in `masked_mean_var`), from
    features (V, h * w * C) flat channels-last, images (V, 3, H * W), feature_hw (h, w), image_hw (H, W),
    projection (V, 3, 4), image_size (V, 2); min_depth camera.MIN_DEPTH_M (an argument: the compiled cache keys
    on this file alone)."""
    n_views = features.shape[0]
    n_feat = features.shape[1] // (feature_hw[0] * feature_hw[1])
    width = n_feat + 3
    samples = np.zeros((n_views, width), np.float32)
    mask = np.zeros(n_views, np.float32)
    mean = np.zeros(width, np.float32)
    spread = np.zeros(width, np.float32)
    offsets = np.zeros(4, np.int64)
    weights = np.zeros(4, np.float32)
    block = np.zeros((2 * width + 2, BLOCK_VOXELS), np.float32)  # out's columns of a block of voxels
    one, two, half, zero = np.float32(1.0), np.float32(2.0), np.float32(0.5), np.float32(0.0)
    fh, fw = np.float32(feature_hw[0]), np.float32(feature_hw[1])
    ih, iw = np.float32(image_hw[0]), np.float32(image_hw[1])
    start = indices[0]
    if indices[-1] - start != len(indices) - 1:
        raise ValueError("_cost_volume_at: indices must be a run of consecutive voxels")
    for b in range(len(indices)):
        i, r = start + b, b % BLOCK_VOXELS
        px, py, pz = centers[i, 0], centers[i, 1], centers[i, 2]
        count = zero
        for v in range(n_views):
            p = projection[v]
            xs, ys, z = _project(p, px, py, pz)
            if not z > min_depth:
                mask[v] = zero
                continue
            u_px, v_px = xs / z, ys / z
            size_u, size_v = image_size[v, 0], image_size[v, 1]
            if not (-half <= u_px <= size_u - half and -half <= v_px <= size_v - half):
                mask[v] = zero
                continue
            mask[v] = one
            count += one
            gu, gv = (two * u_px + one) / size_u - one, (two * v_px + one) / size_v - one
            f = features[v]
            _bilinear_taps(((gu + one) * fw - one) / two, ((gv + one) * fh - one) / two,
                           feature_hw[0], feature_hw[1], n_feat, offsets, weights)  # fmt: skip
            f0, f1 = f[offsets[0] : offsets[0] + n_feat], f[offsets[1] : offsets[1] + n_feat]
            f2, f3 = f[offsets[2] : offsets[2] + n_feat], f[offsets[3] : offsets[3] + n_feat]
            w0, w1, w2, w3 = weights[0], weights[1], weights[2], weights[3]
            sample = samples[v]
            for c in range(n_feat):
                sample[c] = w0 * f0[c] + w1 * f1[c] + w2 * f2[c] + w3 * f3[c]
            _bilinear_taps(((gu + one) * iw - one) / two, ((gv + one) * ih - one) / two,
                           image_hw[0], image_hw[1], 1, offsets, weights)  # fmt: skip
            for c in range(3):
                samples[v, n_feat + c] = _tap_sum(images[v, c], offsets, weights, 0)
        denom = max(count, one)
        seen = one if count > zero else zero
        # masked_mean_var's sums, in its order of views
        mean[:] = zero
        spread[:] = zero
        for v in range(n_views):
            if mask[v] > zero:
                sample = samples[v]
                for c in range(width):
                    mean[c] += sample[c]
        for c in range(width):
            mean[c] /= denom
        for v in range(n_views):
            if mask[v] > zero:
                sample = samples[v]
                for c in range(width):
                    d = sample[c] - mean[c]
                    spread[c] += d * d
        for c in range(width):
            block[c, r] = mean[c] * seen
            block[width + c, r] = spread[c] / denom
        block[2 * width, r] = seen
        block[2 * width + 1, r] = count / np.float32(max_views)
        if r == BLOCK_VOXELS - 1 or b == len(indices) - 1:
            first = start + b - r
            for c in range(2 * width + 2):
                out[c, first : first + r + 1] = block[c, : r + 1]


def cost_volume_numpy(
    features: np.ndarray,
    images: np.ndarray,
    projection: np.ndarray,
    image_size: np.ndarray,
    centers_world: np.ndarray,
    grid_shape: tuple[int, int, int],
    max_views: int,
) -> np.ndarray:
    """`CostVolume.forward` as one compiled pass over the voxels (float32, `compiled.run_in_parts`): each voxel's
    samples of each view are read once and reduced at once, where the graph makes (V, C, N) tensors.
    features (V, C, h, w), images (V, 3, H, W) in [0, 1], projection (V, 3, 4) in pixels of the (W, H) images,
    image_size (V, 2) as (W, H), centers_world (N, 3) the voxel centres (m, world) in the order of grid_shape,
    max_views the model's (the view-count channel is count / max_views) -> (1, 2(C+3)+2, nx, ny, nz) float32.
    The projections must be finite (the engine's poses are validated)."""
    n_views = len(features)
    features_hwc = np.ascontiguousarray(np.asarray(features, np.float32).transpose(0, 2, 3, 1)).reshape(n_views, -1)
    images_flat = np.ascontiguousarray(images, np.float32).reshape(n_views, 3, -1)
    centers = np.ascontiguousarray(centers_world, np.float32)
    out = np.empty((cost_volume_channels(features.shape[1]), len(centers)), np.float32)
    run_in_parts(
        _cost_volume_at,
        np.arange(len(centers)),
        centers,
        features_hwc,
        np.array(features.shape[2:], np.int64),
        images_flat,
        np.array(images.shape[2:], np.int64),
        np.ascontiguousarray(projection, np.float32),
        np.ascontiguousarray(image_size, np.float32),
        int(max_views),
        np.float32(MIN_DEPTH_M),
        out,
    )
    return out.reshape(1, len(out), *grid_shape)


@compiled
def _mlp_rows_at(
    indices, points, volume, lo, size, images, image_hw, projection, image_size, taps, share_of_views, min_depth, rows
):  # pragma: no cover - compiled; covered through mlp_input_rows
    """rows[i] for each point i of `indices` of points (N, 3) float32 (world): the trilinear features of `volume`
    (nx, ny, nz, C) channels-last over the box lo (3,) + size (3,) (grid_sample's trilinear rule, border padding,
    align_corners=False),
    then with V > 0 views `point_colour_stats`' columns at the K pixel offsets `taps` (K, 2), then the position
    normalised to [-1, 1] over the box. images (V, 3, H * W) flat per channel with image_hw their (H, W),
    projection (V, 3, 4) in pixels of the (W, H) of image_size (V, 2). float32 throughout, in the torch path's order
    of operations."""
    nx, ny, nz, n_ch = volume.shape
    flat = volume.reshape(-1)
    n_views, n_taps = projection.shape[0], taps.shape[0]
    n_stats = 3 * n_taps
    ih, iw = np.float32(image_hw[0]), np.float32(image_hw[1])
    samples = np.zeros((max(n_views, 1), max(n_stats, 1)), np.float32)
    seen = np.zeros(max(n_views, 1), np.bool_)
    offsets = np.zeros(4, np.int64)
    weights = np.zeros(4, np.float32)
    one, two, half, zero = np.float32(1.0), np.float32(2.0), np.float32(0.5), np.float32(0.0)
    # grid_sample's voxel coordinate ((p_normalised + 1) n - 1) / 2 is (p - lo) n / size - 1/2, clamped (border)
    sx, sy, sz = np.float32(nx) / size[0], np.float32(ny) / size[1], np.float32(nz) / size[2]
    mx, my, mz = np.float32(nx - 1), np.float32(ny - 1), np.float32(nz - 1)
    for i in indices:
        row = rows[i]
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        cx = min(max((px - lo[0]) * sx - half, zero), mx)
        cy = min(max((py - lo[1]) * sy - half, zero), my)
        cz = min(max((pz - lo[2]) * sz - half, zero), mz)
        x0, y0, z0 = int(cx), int(cy), int(cz)
        fx, fy, fz = cx - np.float32(x0), cy - np.float32(y0), cz - np.float32(z0)
        gx, gy, gz = one - fx, one - fy, one - fz
        x1, y1, z1 = min(x0 + 1, nx - 1), min(y0 + 1, ny - 1), min(z0 + 1, nz - 1)
        b000, b001 = ((x0 * ny + y0) * nz + z0) * n_ch, ((x0 * ny + y0) * nz + z1) * n_ch
        b010, b011 = ((x0 * ny + y1) * nz + z0) * n_ch, ((x0 * ny + y1) * nz + z1) * n_ch
        b100, b101 = ((x1 * ny + y0) * nz + z0) * n_ch, ((x1 * ny + y0) * nz + z1) * n_ch
        b110, b111 = ((x1 * ny + y1) * nz + z0) * n_ch, ((x1 * ny + y1) * nz + z1) * n_ch
        w000, w001, w010, w011 = gx * gy * gz, gx * gy * fz, gx * fy * gz, gx * fy * fz
        w100, w101, w110, w111 = fx * gy * gz, fx * gy * fz, fx * fy * gz, fx * fy * fz
        for ch in range(n_ch):
            row[ch] = (
                w000 * flat[b000 + ch]
                + w001 * flat[b001 + ch]
                + w010 * flat[b010 + ch]
                + w011 * flat[b011 + ch]
                + w100 * flat[b100 + ch]
                + w101 * flat[b101 + ch]
                + w110 * flat[b110 + ch]
                + w111 * flat[b111 + ch]
            )
        col = n_ch
        if n_views > 0:
            count = zero
            for v in range(n_views):
                p = projection[v]
                xs, ys, zs = _project(p, px, py, pz)
                u_px, v_px = xs / max(zs, min_depth), ys / max(zs, min_depth)
                size_u, size_v = image_size[v, 0], image_size[v, 1]
                seen[v] = zs > min_depth and -half <= u_px <= size_u - half and -half <= v_px <= size_v - half
                if not seen[v]:
                    continue
                count += one
                image = images[v]
                for k in range(n_taps):
                    gu = (two * (u_px + taps[k, 0]) + one) / size_u - one
                    gv = (two * (v_px + taps[k, 1]) + one) / size_v - one
                    _bilinear_taps(((gu + one) * iw - one) / two, ((gv + one) * ih - one) / two,
                                   image_hw[0], image_hw[1], 1, offsets, weights)  # fmt: skip
                    for c in range(3):
                        samples[v, c * n_taps + k] = _tap_sum(image[c], offsets, weights, 0)
            denom = max(count, one)
            for s in range(n_stats):  # masked_mean_var's sums, in its order of views
                total = zero
                for v in range(n_views):
                    if seen[v]:
                        total += samples[v, s]
                mean = total / denom
                spread = zero
                for v in range(n_views):
                    if seen[v]:
                        d = samples[v, s] - mean
                        spread += d * d
                row[col + s] = mean
                row[col + n_stats + s] = spread / denom
            col += 2 * n_stats
            if share_of_views > 0:
                row[col] = count / np.float32(share_of_views)
                col += 1
        row[col] = (px - lo[0]) / size[0] * two - one
        row[col + 1] = (py - lo[1]) / size[1] * two - one
        row[col + 2] = (pz - lo[2]) / size[2] * two - one


def mlp_input_rows(
    points_world: np.ndarray,
    volume_xyzc: np.ndarray,
    lo: np.ndarray,
    size: np.ndarray,
    images: np.ndarray | None = None,
    projection: np.ndarray | None = None,
    image_size: np.ndarray | None = None,
    patch_px: float = 0.0,
    share_of_views: int = 0,
    rows: np.ndarray | None = None,
) -> np.ndarray:
    """The renderer MLP's input rows at world points (N, 3), in one compiled pass (`compiled.run_in_parts`): the
    trilinear features of the neural volume as `NeuralField.sample_volume` reads them, from its channels-last copy
    volume_xyzc (nx, ny, nz, C) over the box lo + size (m, world); with images (V, 3, H, W) in [0, 1] (the source
    images), projection (V, 3, 4) and image_size (V, 2),
    `point_colour_stats(patch_px, share_of_views)`; then the position normalised to [-1, 1] -> (N, C [+ colour
    columns] + 3) float32, the first N rows of `rows` where given."""
    colours = images is not None
    n_views = len(images) if colours else 0
    taps = np.array(point_colour_taps(patch_px) if colours else np.zeros((0, 2)), np.float32).reshape(-1, 2)
    n_cols = volume_xyzc.shape[3] + (point_colour_channels(patch_px, share_of_views > 0) if colours else 0) + 3
    points = np.ascontiguousarray(points_world, np.float32)
    out = np.empty((len(points), n_cols), np.float32) if rows is None else rows
    if out.shape[0] < len(points) or out.shape[1] != n_cols or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError(f"rows must be C-contiguous float32 (>= {len(points)}, {n_cols}), got {out.dtype} {out.shape}")
    if colours:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (V, 3, H, W), got {images.shape}")
        images_flat = np.ascontiguousarray(images, np.float32).reshape(n_views, 3, -1)
        image_hw = np.array(images.shape[2:4], np.int64)
        projection = np.ascontiguousarray(projection, np.float32)
        image_size = np.ascontiguousarray(image_size, np.float32)
    else:
        images_flat, image_hw = np.zeros((0, 3, 1), np.float32), np.ones(2, np.int64)
        projection, image_size = np.zeros((0, 3, 4), np.float32), np.zeros((0, 2), np.float32)
    run_in_parts(
        _mlp_rows_at,
        np.arange(len(points)),
        points,
        np.ascontiguousarray(volume_xyzc, np.float32),
        np.ascontiguousarray(lo, np.float32),
        np.ascontiguousarray(size, np.float32),
        images_flat,
        image_hw,
        projection,
        image_size,
        taps,
        int(share_of_views),
        np.float32(MIN_DEPTH_M),
        out,
    )
    return out[: len(points)]


def compile_cost_volume() -> None:
    """Compile `_cost_volume_at` and `_mlp_rows_at` (a few seconds, once per process) on a one-voxel volume, so that a
    server's first request does not pay for them."""
    mlp_input_rows(
        np.zeros((1, 3), np.float32),
        np.zeros((1, 1, 1, 1), np.float32),
        np.zeros(3, np.float32),
        np.ones(3, np.float32),
        np.zeros((1, 3, 2, 2), np.float32),
        np.array([[[1.0, 0.0, 1.0, 0.0], [0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 0.0]]], np.float32),
        np.array([[2.0, 2.0]], np.float32),
    )
    cost_volume_numpy(
        np.zeros((1, 1, 2, 2), np.float32),
        np.zeros((1, 3, 2, 2), np.float32),
        np.array([[[1.0, 0.0, 1.0, 0.0], [0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 0.0]]], np.float32),
        np.array([[2.0, 2.0]], np.float32),
        np.array([[0.0, 0.0, 1.0]], np.float32),
        (1, 1, 1),
        1,
    )
