"""Image encodings of the client: PNG (zlib only), JPEG (Pillow, the ``jpeg`` extra) and the media type and size of
encoded images. The array form and the header sniffing are the protocol's (`occupancy_client.protocol`).
"""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np

from occupancy_client.protocol import MEDIA_TYPES, PNG_MAGIC, header_size, image_format

# ---------------------------------------------------------------- PNG


def _chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def encode_png(image: np.ndarray, level: int = 6) -> bytes:
    """Encode an image as PNG with zlib only.

    :param image: (H, W) gray, (H, W, 3) RGB or (H, W, 4) RGBA; uint8, or uint16 (written 16-bit, e.g. depth in mm).
    Non-interlaced, filter type 0 (none) on every row; decodes with any PNG reader.
    """
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (3, 4)):
        raise ValueError(f"PNG needs an (H, W), (H, W, 3) or (H, W, 4) array, got shape {list(a.shape)}")
    if a.dtype == np.uint8:
        depth = 8
    elif a.dtype == np.uint16:
        depth = 16
    elif a.dtype == np.bool_:
        a, depth = a.astype(np.uint8) * 255, 8
    else:
        raise ValueError(f"PNG needs uint8 or uint16 pixels, got {a.dtype} (convert, e.g. np.clip(x, 0, 255).astype)")
    h, w = a.shape[:2]
    if h == 0 or w == 0:
        raise ValueError("PNG image must not be empty")
    color_type = 0 if a.ndim == 2 else {3: 2, 4: 6}[a.shape[2]]  # gray, RGB, RGBA
    rows = np.ascontiguousarray(a.astype(a.dtype.newbyteorder(">"), copy=False)).reshape(h, -1).view(np.uint8)
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()
    header = struct.pack(">IIBBBBB", w, h, depth, color_type, 0, 0, 0)
    return PNG_MAGIC + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(raw, level)) + _chunk(b"IEND", b"")


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    """RGB (H, W, 3) or gray (H, W) uint8 -> JPEG bytes; needs Pillow (the ``jpeg`` extra of the client)."""
    try:
        from PIL import Image
    except ImportError:
        raise ImportError(
            "JPEG encoding needs Pillow: pip install 'workspace-occupancy-client[jpeg]' (or use format='png', "
            "which needs nothing extra)"
        ) from None
    a = np.asarray(image)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise ValueError(f"JPEG needs uint8 (H, W) or (H, W, 3) pixels, got {a.dtype} {list(a.shape)}")
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"JPEG quality must be in 1..100, got {quality}")
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(a)).save(buf, format="JPEG", quality=int(quality))
    return buf.getvalue()


def image_info(data: bytes) -> tuple[str, int, int]:
    """Media type and size of PNG or JPEG bytes from their header: ``("image/png", width, height)``.

    Raises ValueError for anything else.
    """
    fmt = image_format(data)
    if fmt is None:
        raise ValueError("image bytes are neither PNG nor JPEG")
    size = header_size(data)
    if size is None:
        raise ValueError(f"{fmt.upper()} header is truncated or unreadable")
    return MEDIA_TYPES[fmt], *size


def decode_png(data: bytes) -> np.ndarray:
    """Decode a non-interlaced 8/16-bit gray, gray+alpha, RGB or RGBA PNG (all five row filters) with zlib only.

    Returns (H, W) or (H, W, C) uint8 / uint16. Enough for what the service returns; not a general PNG library
    (palette and interlaced images raise ValueError).
    """
    if data[:8] != PNG_MAGIC:
        raise ValueError("not a PNG")
    pos, idat, header = 8, [], None
    while pos + 8 <= len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        payload = data[pos + 8 : pos + 8 + length]
        pos += 12 + length
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", payload)
        elif kind == b"IDAT":
            idat.append(payload)
        elif kind == b"IEND":
            break
    if header is None:
        raise ValueError("PNG without IHDR")
    w, h, depth, color_type, _, _, interlace = header
    channels = {0: 1, 2: 3, 4: 2, 6: 4}.get(color_type)
    if channels is None or depth not in (8, 16) or interlace:
        raise ValueError(f"unsupported PNG (color type {color_type}, bit depth {depth}, interlace {interlace})")
    bpp = channels * depth // 8
    stride = w * bpp
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8).reshape(h, stride + 1)
    out = np.zeros((h, stride), np.uint8)
    prev = np.zeros(stride, np.int32)
    for y in range(h):
        ftype, line = raw[y, 0], raw[y, 1:].astype(np.int32)
        if ftype == 0:
            cur = line
        elif ftype == 2:
            cur = (line + prev) & 0xFF
        else:  # Sub, Average, Paeth depend on the already decoded left neighbour: go byte group by byte group
            cur = np.zeros(stride, np.int32)
            for x in range(stride):
                a = cur[x - bpp] if x >= bpp else 0
                b = prev[x]
                c = prev[x - bpp] if x >= bpp else 0
                if ftype == 1:
                    pred = a
                elif ftype == 3:
                    pred = (a + b) >> 1
                elif ftype == 4:
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                else:
                    raise ValueError(f"bad PNG filter type {ftype}")
                cur[x] = (line[x] + pred) & 0xFF
        out[y] = cur
        prev = cur
    pixels = out.view(">u2").astype(np.uint16) if depth == 16 else out
    return pixels.reshape(h, w, channels) if channels > 1 else pixels.reshape(h, w)
