"""Array form, PNG encoder (checked with cv2 and Pillow as oracles), JPEG, image headers."""

from __future__ import annotations

import base64
import builtins
import io

import numpy as np
import pytest

from occupancy_client.encoding import decode_png, encode_jpeg, encode_png, image_info
from occupancy_client.protocol import decode_array, encode_array

cv2 = pytest.importorskip("cv2")


@pytest.mark.parametrize("dtype", ["bool", "uint8", "uint16", "int32", "int64", "float16", "float32", "float64"])
def test_array_roundtrip(dtype):
    a = (np.arange(24).reshape(2, 3, 4) % 5).astype(dtype)
    obj = encode_array(a)
    assert obj["dtype"] == dtype and obj["shape"] == [2, 3, 4]
    # little-endian C-order bytes, whatever the input's layout
    assert base64.b64decode(obj["data"]) == np.ascontiguousarray(a).astype(np.dtype(dtype).newbyteorder("<")).tobytes()
    b = decode_array(obj)
    assert b.dtype == a.dtype and b.shape == a.shape and np.array_equal(a, b)
    b[0, 0, 0] = 1  # writable copy


def test_array_big_endian_and_fortran_input():
    a = np.asfortranarray(np.arange(6, dtype=">f4").reshape(2, 3))
    obj = encode_array(a)
    assert obj["dtype"] == "float32"
    assert base64.b64decode(obj["data"]) == np.arange(6, dtype="<f4").tobytes()
    assert np.array_equal(decode_array(obj), np.arange(6).reshape(2, 3))


def test_array_length_mismatch_is_an_error():
    obj = encode_array(np.zeros(3, np.float32))
    obj["shape"] = [4]
    with pytest.raises(ValueError, match="needs 16"):
        decode_array(obj)


@pytest.mark.parametrize("shape", [(27, 48, 3), (5, 7, 4), (9, 11), (1, 1, 3)])
def test_png_decodes_with_cv2_and_pillow(shape):
    a = np.random.default_rng(1).integers(0, 256, shape, dtype=np.uint8)
    png = encode_png(a)
    assert image_info(png) == ("image/png", shape[1], shape[0])
    got = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    if a.ndim == 3:
        got = cv2.cvtColor(got, cv2.COLOR_BGR2RGB if shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
    assert np.array_equal(got, a)
    PIL = pytest.importorskip("PIL.Image")
    assert np.array_equal(np.asarray(PIL.open(io.BytesIO(png))), a)


def test_png_16_bit_depth_decodes_with_cv2():
    mm = np.random.default_rng(2).integers(0, 65536, (13, 17), dtype=np.uint16)
    png = encode_png(mm)
    got = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert got.dtype == np.uint16 and np.array_equal(got, mm)


def test_decode_png_reads_cv2_output_with_filters():
    # cv2 (libpng) picks Sub/Up/Average/Paeth filters adaptively: all must decode
    a = np.random.default_rng(3).integers(0, 256, (16, 20, 3), dtype=np.uint8)
    a[:, :10] = 40  # smooth areas make libpng choose non-trivial filters
    ok, buf = cv2.imencode(".png", a[..., ::-1])
    assert ok
    assert np.array_equal(decode_png(buf.tobytes()), a)
    mm = (np.arange(20 * 16).reshape(16, 20) * 97).astype(np.uint16)
    ok, buf = cv2.imencode(".png", mm)
    assert np.array_equal(decode_png(buf.tobytes()), mm)


def test_png_rejects_float_images():
    with pytest.raises(ValueError, match="uint8 or uint16"):
        encode_png(np.zeros((4, 4, 3), np.float32))


def test_jpeg_with_pillow():
    pytest.importorskip("PIL")
    a = np.full((24, 32, 3), 120, np.uint8)
    jpg = encode_jpeg(a, quality=80)
    assert image_info(jpg) == ("image/jpeg", 32, 24)
    got = cv2.cvtColor(cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.abs(got.astype(int) - 120).max() <= 2


def test_jpeg_without_pillow_is_a_clear_error(monkeypatch):
    real_import = builtins.__import__

    def no_pil(name, *args, **kw):
        if name == "PIL" or name.startswith("PIL."):
            raise ImportError("No module named 'PIL'")
        return real_import(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", no_pil)
    with pytest.raises(ImportError, match=r"needs Pillow.*\[jpeg\].*png"):
        encode_jpeg(np.zeros((4, 4, 3), np.uint8))


def test_image_info_rejects_other_bytes():
    with pytest.raises(ValueError, match="neither PNG nor JPEG"):
        image_info(b"GIF89a....")
