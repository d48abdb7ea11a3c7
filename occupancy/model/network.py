"""The occupancy network: encode source views once, build the world-frame neural volume, answer point queries.

Shape of use (as pixelNeRF): `volume = net.encode_volume(views)`, then `net.query(volume, points_world, ...)`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from occupancy.camera import Camera, CameraError, workspace_window
from occupancy.config import ModelConfig
from occupancy.grid import WorkspaceGrid
from occupancy.model.cost_volume import CostVolume, cost_volume_channels
from occupancy.model.encoder import build_encoder
from occupancy.model.renderer import NeuralField
from occupancy.model.unet import UNet3D
from occupancy.model_files import ModelFileError


@dataclass
class SourceViews:
    """Source views at the model's image size.

    images: (V, 3, H, W) float in [0, 1]; projection: (V, 3, 4) world -> model-image pixels;
    image_size: (V, 2) (W, H); cameras: the resized, undistorted cameras.
    """

    images: torch.Tensor
    projection: torch.Tensor
    image_size: torch.Tensor
    cameras: list[Camera]

    def to(self, device: torch.device) -> SourceViews:
        return SourceViews(self.images.to(device), self.projection.to(device), self.image_size.to(device), self.cameras)

    def with_cameras(self, cameras: list[Camera]) -> SourceViews:
        """The same images seen from `cameras` (the model's image size, undistorted), e.g. with refined poses."""
        projection = torch.stack([torch.from_numpy(c.projection_matrix).float() for c in cameras])
        return SourceViews(self.images, projection.to(self.projection.device), self.image_size, cameras)


def prepare_views(
    cameras: list[Camera], images_rgb: list[np.ndarray], width: int, height: int, workspace: WorkspaceGrid | None = None
) -> SourceViews:
    """Undistort (cv2), crop and resize RGB uint8 images (H, W, 3) to (width, height), adjusting K (resize by the
    half-pixel rule). workspace: the model's grid (its box, m, world; `OccupancyNet.grid`, the engine's
    `workspace`): each view is first cropped
    to the window of its image that holds the box (`camera.workspace_window`, at the model's aspect ratio), so that
    a far or wide-angle camera shows the box at the scale of one that frames it; a view that frames the box already
    is left whole. None: whole images."""
    images = torch.empty((len(cameras), 3, height, width))
    projections, model_cams = [], []
    for i, (cam, rgb) in enumerate(zip(cameras, images_rgb, strict=True)):
        rgb = cam.undistort_image(rgb)
        cam = cam.undistorted()
        window = None
        if workspace is not None:
            window = workspace_window(cam, workspace.bounds_min, workspace.bounds_max, width / height)
        if window is not None:
            x0, y0, w, h = window
            try:
                cam = cam.cropped(x0, y0, w, h)
                rgb = rgb[y0 : y0 + h, x0 : x0 + w]
            except CameraError:  # a window whose intrinsics are out of range: the whole image
                pass
        if (cam.width, cam.height) != (width, height):
            interp = cv2.INTER_AREA if width < cam.width else cv2.INTER_LINEAR
            rgb = cv2.resize(np.ascontiguousarray(rgb), (width, height), interpolation=interp)
            cam = cam.resized(width, height)
        images[i].copy_(torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1))  # uint8 -> float, exact
        projections.append(torch.from_numpy(cam.projection_matrix).float())
        model_cams.append(cam)
    size = torch.tensor([[width, height]] * len(cameras), dtype=torch.float32)
    return SourceViews(images.div_(255.0), torch.stack(projections), size, model_cams)


class OccupancyNet(nn.Module):
    """Encoder + world-frame cost volume + 3-D U-Net + renderer MLP.

    The cost volume spans `config.bounds_*` at `config.cost_volume_voxel_size`; queries interpolate the neural
    volume trilinearly (voxel centres at origin + (i + 0.5) * s, as the workspace grid).
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.grid = WorkspaceGrid(config.bounds_min, config.bounds_max, config.cost_volume_voxel_size)
        self.register_buffer("image_mean", torch.tensor(config.image_mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(config.image_std).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("volume_origin", torch.tensor(self.grid.origin, dtype=torch.float32), persistent=False)
        self.register_buffer(
            "volume_extent",
            torch.tensor(np.asarray(self.grid.shape) * self.grid.voxel_size, dtype=torch.float32),
            persistent=False,
        )
        self.encoder = build_encoder(config)
        self.cost_volume = CostVolume(torch.from_numpy(self.grid.centers()), self.grid.shape, config.max_views)
        self.unet = UNet3D(cost_volume_channels(config.feature_channels), config.volume_channels, config.unet_channels)
        self.field = NeuralField.from_config(config)

    def normalize(self, images: torch.Tensor) -> torch.Tensor:
        """images (V, 3, H, W) in [0, 1] -> the encoder's input normalisation."""
        return (images - self.image_mean) / self.image_std

    def encode_volume(self, views: SourceViews) -> torch.Tensor:
        """Source views -> neural volume (1, 8, nx, ny, nz)."""
        features = self.encoder(self.normalize(views.images))
        cost = self.cost_volume(features.float(), views.images, views.projection, views.image_size)
        return self.unet(cost)

    def alpha(self, volume: torch.Tensor, points_world: torch.Tensor, views: SourceViews | None = None) -> torch.Tensor:
        """Occupancy alpha (N,) at world points (N, 3); `views` are needed where `config.point_colours`."""
        return self.field.alpha(volume, points_world, views)

    def radiance(
        self,
        volume: torch.Tensor,
        points_world: torch.Tensor,
        view_dirs: torch.Tensor,
        views: SourceViews | None = None,
    ):
        """sigma (N,), rgb (N, 3) at world points (N, 3) seen along unit directions (N, 3)."""
        return self.field.radiance(volume, points_world, view_dirs, views)


def build_model(config: ModelConfig) -> OccupancyNet:
    return OccupancyNet(config)


def read_checkpoint(path: str | Path) -> dict:
    """A training checkpoint or model file (model.pt) as its dict, weights only; ModelFileError naming the file
    where it is missing, not a torch file or not one of this project's (no model_config and model)."""
    if not Path(path).is_file():
        raise ModelFileError(path, "no such model file" if not Path(path).exists() else "not a file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch's unpickling and zip errors share no base class
        raise ModelFileError(path, f"is not a model file ({type(e).__name__}: {str(e)[:200]})") from None
    if not (isinstance(ckpt, dict) and all(isinstance(ckpt.get(k), dict) for k in ("model_config", "model"))):
        raise ModelFileError(path, "is not a model file of this project: no model_config and model in it")
    return ckpt


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> tuple[OccupancyNet, dict]:
    """Load a training checkpoint or shipped model file -> (model in eval mode, metadata dict)."""
    ckpt = read_checkpoint(path)
    config = ModelConfig.from_dict(ckpt["model_config"], f"{path}: model_config")
    model = build_model(config)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        raise ModelFileError(path, f"its weights do not fit its model_config ({str(e)[:200]})") from None
    model.eval()
    return model, ckpt
