"""The JSON array form of the API: {"dtype": "float32", "shape": [..], "data": base64 of the little-endian C-order
bytes}."""

from __future__ import annotations

import base64
import binascii

import numpy as np

DTYPES = ("bool", "uint8", "uint16", "int16", "int32", "int64", "float16", "float32", "float64")


class ArrayError(ValueError):
    """A malformed array payload; `field` names the offending part (relative to the array's own field)."""

    def __init__(self, field_name: str, problem: str):
        super().__init__(f"{field_name}: {problem}")
        self.field = field_name
        self.problem = problem


def b64decode(text: str, field_name: str = "data") -> bytes:
    """Strict base64 (standard alphabet, padding required; whitespace and a data: URI prefix are tolerated)."""
    if text.startswith("data:") and "," in text[:100]:
        text = text.split(",", 1)[1]
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as e:
        squeezed = "".join(text.split())  # line-wrapped base64 (e.g. from the `base64` tool)
        if squeezed != text:
            try:
                return base64.b64decode(squeezed, validate=True)
            except (binascii.Error, ValueError):
                pass
        raise ArrayError(field_name, f"is not valid base64 ({e})") from None


def encode_array(a: np.ndarray) -> dict:
    a = np.asarray(a)
    if a.dtype.name not in DTYPES:
        raise TypeError(f"unsupported dtype {a.dtype}")
    le = a.astype(a.dtype.newbyteorder("<"), copy=False)
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": base64.b64encode(np.ascontiguousarray(le)).decode()}


def decode_array(dtype: str, shape: list[int], data: str) -> np.ndarray:
    """Array form -> ndarray (native byte order); ArrayError names dtype, shape or data."""
    if dtype not in DTYPES:
        raise ArrayError("dtype", f"unknown dtype {dtype!r}; choose from {list(DTYPES)}")
    if any(int(n) < 0 for n in shape):
        raise ArrayError("shape", f"must hold non-negative sizes, got {list(shape)}")
    raw = b64decode(data, "data")
    dt = np.dtype(dtype).newbyteorder("<")
    count = 1
    for n in shape:
        count *= int(n)
    if count * dt.itemsize != len(raw):
        raise ArrayError(
            "data", f"holds {len(raw)} bytes, but dtype {dtype} with shape {list(shape)} needs {count * dt.itemsize}"
        )
    return np.frombuffer(raw, dt).reshape([int(n) for n in shape]).astype(dt.newbyteorder("="))
