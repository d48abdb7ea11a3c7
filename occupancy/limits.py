"""The engine's per-request limits (`EngineLimits`), without torch: the service's settings and schemas read them
at start-up and `occupancy --help` builds its flags from them."""

from __future__ import annotations

from dataclasses import dataclass

from occupancy_client.protocol import MAX_VIEWS


@dataclass(frozen=True)
class EngineLimits:
    max_views: int = MAX_VIEWS
    max_image_pixels: int = 4096 * 3072
    max_voxels: int = 2_000_000
    max_points: int = 1_000_000
    max_depth_pixels: int = 4 * 1280 * 1024
    max_rgb_pixels: int = 320 * 240  # depth pixels with rgb: true (each renders every ray sample)
    max_spheres: int = 10_000  # collision spheres of one request

    def to_dict(self) -> dict:
        return dict(self.__dict__)
