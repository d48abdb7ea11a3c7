"""The world-frame generalizable NeRF: encoder, cost volume, 3-D U-Net, renderer MLP."""

from occupancy.model.network import OccupancyNet, build_model, load_checkpoint

__all__ = ["OccupancyNet", "build_model", "load_checkpoint"]
