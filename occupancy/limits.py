"""The engine's per-request limits (`EngineLimits`), without torch: the service's settings and schemas read them
at start-up and `occupancy --help` builds its flags from them."""

from __future__ import annotations

from dataclasses import dataclass

from occupancy_client.protocol import MAX_VIEWS

DECODE_PASSES_PER_VIEW = 12  # see EngineLimits.max_decode_pixel_passes


@dataclass(frozen=True)
class EngineLimits:
    max_views: int = MAX_VIEWS
    max_image_pixels: int = 4096 * 3072
    max_voxels: int = 2_000_000
    max_points: int = 1_000_000
    max_depth_pixels: int = 4 * 1280 * 1024
    # depth pixels with rgb: true; colour runs the full MLP at every ray sample that can show (`_render_rgb`): a
    # 320 x 240 map took 1.6-2.1 s on 2 cores (every sample: 11.5 s)
    max_rgb_pixels: int = 320 * 240
    max_spheres: int = 10_000  # collision spheres of one request

    @property
    def max_decode_pixel_passes(self) -> int:
        """Pixels times decode passes (a JPEG's scans, a PNG's one) over a request's images: every view at the
        pixel limit as a progressive JPEG of DECODE_PASSES_PER_VIEW scans (libjpeg's have 10)."""
        return self.max_views * self.max_image_pixels * DECODE_PASSES_PER_VIEW

    def to_dict(self) -> dict:
        """The limits by name, the derived one included."""
        return {**self.__dict__, "max_decode_pixel_passes": self.max_decode_pixel_passes}
