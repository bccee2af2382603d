"""PNG writer: every level and deflate backend decodes (by OpenCV's libpng) to the exact pixels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from fusionloc.dataset import png
from fusionloc.errors import InputError


def _decode(data: bytes, flags: int) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    assert image is not None
    return image


def _images(rng):
    photo = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    photo[:, :20] = 255 - np.arange(20, dtype=np.uint8)[None, :, None]  # wrap-around in the Sub filter
    sparse = np.zeros((29, 41), np.uint16)
    sparse.flat[rng.choice(sparse.size, 60, replace=False)] = rng.integers(1, 65536, 60)
    sparse[0, 0], sparse[-1, -1] = 65535, 1
    return photo, sparse


@pytest.mark.parametrize("backend", ["isal", "zlib"])
@pytest.mark.parametrize("level", [0, 1, 6, 9])
def test_png_round_trip(monkeypatch, backend, level):
    if backend == "zlib":
        monkeypatch.setattr(png, "isal_zlib", None)
    elif png.isal_zlib is None:
        pytest.skip("isal is not installed")
    photo, sparse = _images(np.random.default_rng(level))
    rgb = _decode(png.encode_png(photo, level), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(rgb, photo[..., ::-1])  # OpenCV returns BGR
    rng16 = _decode(png.encode_png(sparse, level), cv2.IMREAD_UNCHANGED)
    assert rng16.dtype == np.uint16
    np.testing.assert_array_equal(rng16, sparse)


def test_png_views_and_single_pixels():
    photo, sparse = _images(np.random.default_rng(1))
    view = photo[::2, 5:40]  # not contiguous
    np.testing.assert_array_equal(_decode(png.encode_png(view), cv2.IMREAD_COLOR), view[..., ::-1])
    np.testing.assert_array_equal(_decode(png.encode_png(sparse[:1, :1]), cv2.IMREAD_UNCHANGED), sparse[:1, :1])
    assert png.encode_png(photo).startswith(png.SIGNATURE)


def test_png_bad_input():
    with pytest.raises(InputError, match="image: expected"):
        png.encode_png(np.zeros((4, 4), np.float32))
    with pytest.raises(InputError, match="image: expected"):
        png.encode_png(np.zeros((4, 4, 4), np.uint8))
    with pytest.raises(InputError, match="image: expected a non-empty"):
        png.encode_png(np.zeros((0, 4, 3), np.uint8))
    with pytest.raises(InputError, match="compression level"):
        png.encode_png(np.zeros((4, 4), np.uint16), 10)
