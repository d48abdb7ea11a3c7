"""Encoded source images: cheap checks before decoding (format and size in the header, read by the protocol's
`image_format` / `header_size`; JPEG scan count) and the decoder itself.

Reading the size from the header rejects an image whose declared size or pixel count is wrong before memory is
spent on it (a small PNG can decode to gigabytes). A progressive JPEG may hold any number of scans, each decoded
over the whole image, so decode time is bounded only with a cap on the scans (MAX_JPEG_SCANS per image; a request's
pixels times passes, `decode_passes`, against `EngineLimits.max_decode_pixel_passes`). Pixels are taken as
stored: an EXIF orientation tag is ignored (a JPEG's EXIF segment or a PNG's eXIf chunk), since a posed camera's K
describes the stored pixel grid. The model reads colour: a grey image (one channel, with or without alpha) is
refused, a 16-bit PNG is read at its high byte (full-range data: value / 256) and an alpha channel is dropped.
"""

from __future__ import annotations

import cv2
import numpy as np
import simplejpeg

from occupancy_client.protocol import header_size, image_format

MAX_JPEG_SCANS = 64  # a progressive JPEG from libjpeg has 10 scans (6 in grey)
JPEG_SOS = b"\xff\xda"


def jpeg_scan_count(data: bytes) -> int:
    """Upper bound of the number of scans of a JPEG: its start-of-scan markers (FF DA). In entropy-coded data a
    0xFF byte is always followed by 0x00 or a marker, so no scan goes uncounted; a thumbnail embedded in an EXIF
    segment adds its own scans."""
    return data.count(JPEG_SOS)


class ImageError(ValueError):
    """An image that cannot be used; `problem` says why."""

    def __init__(self, problem: str):
        super().__init__(problem)
        self.problem = problem


def decode_passes(data: bytes) -> int:
    """How many times decoding goes over the image's pixels: a JPEG's scans (`jpeg_scan_count`; a scan of a few
    bytes still costs a pass over the whole image), 1 for a PNG."""
    return jpeg_scan_count(data) if image_format(data) == "jpeg" else 1


def inspect_image(data: bytes, max_pixels: int) -> tuple[int, int]:
    """(width, height) of PNG or JPEG bytes from the header, after the checks that need no decoding: the format,
    the pixel count against `max_pixels` and a JPEG's scans against MAX_JPEG_SCANS. ImageError otherwise."""
    if not data:
        raise ImageError("image is empty")
    fmt = image_format(data)
    if fmt is None:
        raise ImageError("is not a PNG or JPEG image (bad magic bytes)")
    size = header_size(data)
    if size is None:
        raise ImageError("image header is truncated or unreadable")
    if size[0] * size[1] > max_pixels:
        raise ImageError(f"{size[0]}x{size[1]} = {size[0] * size[1]} pixels, over the limit of {max_pixels}")
    if fmt == "jpeg" and jpeg_scan_count(data) > MAX_JPEG_SCANS:
        raise ImageError(f"JPEG has {jpeg_scan_count(data)} scans, over the limit of {MAX_JPEG_SCANS}")
    return size


PNG_COLOUR_TYPE_OFFSET = 25  # IHDR's colour type: signature (8), chunk length and type (8), width, height, bit depth
PNG_GREY_TYPES = (0, 4)  # grey, grey with alpha
GREY_IMAGE = "is a grey (single-channel) image: the model reads colour (RGB) images"


def is_grey(data: bytes) -> bool:
    """Whether PNG or JPEG bytes (header checked by `inspect_image`) hold a grey image: the PNG's colour type, the
    JPEG's colour space. A colour image whose three channels happen to be equal is not grey here."""
    fmt = image_format(data)
    if fmt == "jpeg":
        try:
            return simplejpeg.decode_jpeg_header(data)[2] == "Gray"
        except ValueError:
            return False  # unreadable: decoding says why
    return fmt == "png" and len(data) > PNG_COLOUR_TYPE_OFFSET and data[PNG_COLOUR_TYPE_OFFSET] in PNG_GREY_TYPES


def decode_rgb(data: bytes, max_pixels: int) -> np.ndarray:
    """PNG or JPEG bytes -> RGB uint8 (H, W, 3), pixels as stored (EXIF orientation ignored), after the checks of
    `inspect_image`; ImageError for those, for a grey image (`is_grey`) and for bytes that do not decode to the
    header's size. A JPEG is decoded by libjpeg-turbo through simplejpeg with its warnings as errors: damaged
    entropy-coded data decodes with a warning only ("Corrupt JPEG data: premature end of data segment"), to pixels
    that are mostly wrong. A PNG is decoded by OpenCV, which would apply an eXIf chunk's orientation without
    IMREAD_IGNORE_ORIENTATION."""
    size = inspect_image(data, max_pixels)
    if is_grey(data):
        raise ImageError(GREY_IMAGE)
    if image_format(data) == "jpeg":
        try:
            rgb = simplejpeg.decode_jpeg(data, colorspace="RGB", strict=True)
        except ValueError as e:
            raise ImageError(f"is a damaged JPEG ({e})") from None
    else:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        if bgr is None:
            raise ImageError("image bytes are not a decodable PNG or JPEG")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if (rgb.shape[1], rgb.shape[0]) != size:
        raise ImageError(f"decodes to {rgb.shape[1]}x{rgb.shape[0]} but its header says {size[0]}x{size[1]}")
    return rgb
