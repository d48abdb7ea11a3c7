"""Wire encodings shared by the sync and async clients: JSON arrays, PNG, image headers.

Arrays in JSON are ``{"dtype": "float32", "shape": [..], "data": "<base64 of little-endian C-order bytes>"}``
(see the project's CONVENTIONS.md). PNG encoding needs only zlib; JPEG needs Pillow (the ``jpeg`` extra).
"""

from __future__ import annotations

import base64
import io
import struct
import zlib

import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------- arrays


def encode_array(array) -> dict:
    """numpy array (any shape) -> ``{"dtype", "shape", "data"}`` with little-endian C-order base64 bytes."""
    a = np.asarray(array)
    if a.dtype == object or a.dtype.kind in "USV":
        raise TypeError(f"cannot send an array of dtype {a.dtype}; use a numeric or bool dtype")
    le = a.astype(a.dtype.newbyteorder("<"), copy=False)
    return {
        "dtype": le.dtype.name,
        "shape": list(a.shape),
        "data": base64.b64encode(np.ascontiguousarray(le).tobytes()).decode("ascii"),
    }


def decode_array(obj: dict) -> np.ndarray:
    """``{"dtype", "shape", "data"}`` -> numpy array in native byte order (a fresh, writable copy)."""
    try:
        dtype = np.dtype(obj["dtype"]).newbyteorder("<")
        shape = tuple(int(n) for n in obj["shape"])
        raw = base64.b64decode(obj["data"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"not an encoded array ({e}): keys {sorted(obj) if isinstance(obj, dict) else obj!r}") from e
    count = int(np.prod(shape, dtype=np.int64))
    if len(raw) != count * dtype.itemsize:
        raise ValueError(
            f"array data holds {len(raw)} bytes, dtype {dtype.name} x shape {list(shape)} needs "
            f"{count * dtype.itemsize}"
        )
    return np.frombuffer(raw, dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="))


def is_encoded_array(obj) -> bool:
    return isinstance(obj, dict) and {"dtype", "shape", "data"} <= obj.keys()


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
    return PNG_SIGNATURE + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(raw, level)) + _chunk(b"IEND", b"")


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
    if data[:8] == PNG_SIGNATURE:
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise ValueError("truncated PNG (no IHDR chunk)")
        w, h = struct.unpack(">II", data[16:24])
        return "image/png", int(w), int(h)
    if data[:2] == b"\xff\xd8":
        i = 2
        while i + 4 <= len(data):
            if data[i] != 0xFF:
                i += 1
                continue
            marker = data[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
                i += 1 if marker == 0xFF else 2
                continue
            (length,) = struct.unpack(">H", data[i + 2 : i + 4])
            # SOF0..SOF15 except DHT (C4), JPG (C8), DAC (CC) carry the frame size
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                if i + 9 > len(data):
                    break
                h, w = struct.unpack(">HH", data[i + 5 : i + 9])
                return "image/jpeg", int(w), int(h)
            i += 2 + length
        raise ValueError("JPEG without a frame header (SOF marker)")
    raise ValueError("image bytes are neither PNG nor JPEG")


def decode_png(data: bytes) -> np.ndarray:
    """Decode a non-interlaced 8/16-bit gray, gray+alpha, RGB or RGBA PNG (all five row filters) with zlib only.

    Returns (H, W) or (H, W, C) uint8 / uint16. Enough for what the service returns; not a general PNG library
    (palette and interlaced images raise ValueError).
    """
    if data[:8] != PNG_SIGNATURE:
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


def b64encode(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def b64decode(text: str) -> bytes:
    return base64.b64decode(text)
