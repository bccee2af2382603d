"""PNG encoding of the dataset's images: 8-bit RGB photos and 16-bit grey range images. No file I/O.

The file is written directly (signature, IHDR, one IDAT, IEND: PNG spec, ISO/IEC 15948) because
its deflate step decides the speed. Level 1, the fast setting, deflates with ISA-L (python-isal)
where it is installed, about 2.5x faster than zlib on photos; without it, zlib with the strategy
that suits each kind (Huffman-only for photos, run-length for sparse range images). Photos are
filtered with Sub (each byte minus the same channel of the pixel to its left), range images are
not filtered. Other levels are zlib's, with its default strategy. Any PNG reader decodes the result.
"""

from __future__ import annotations

import struct
import zlib
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusionloc.errors import InputError

try:
    from isal import isal_zlib
except ImportError:  # a platform without isal wheels: zlib writes the same format, slower
    isal_zlib = None  # type: ignore[assignment]

SIGNATURE = b"\x89PNG\r\n\x1a\n"
ISAL_LEVEL = 2  # of ISA-L's 0-3: within 10% of the fastest and of the smallest on both photos and range images
FILTER_NONE, FILTER_SUB = 0, 1


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(kind)))


def _scanlines(image: NDArray[Any]) -> tuple[bytes, int, int]:
    """Filtered scanlines, bit depth and colour type (2 = RGB, 0 = grey) of an RGB uint8 or uint16 image."""
    if image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3:
        h = image.shape[0]
        rows = np.ascontiguousarray(image).reshape(h, -1)
        lines = np.empty((h, 1 + rows.shape[1]), dtype=np.uint8)
        lines[:, 0] = FILTER_SUB
        lines[:, 1:4] = rows[:, :3]
        np.subtract(rows[:, 3:], rows[:, :-3], out=lines[:, 4:])  # modulo 256, as the Sub filter is defined
        return lines.tobytes(), 8, 2
    if image.dtype == np.uint16 and image.ndim == 2:
        h, w = image.shape
        lines = np.empty((h, 1 + 2 * w), dtype=np.uint8)
        lines[:, 0] = FILTER_NONE
        lines[:, 1:] = image.astype(">u2").view(np.uint8).reshape(h, 2 * w)  # PNG samples are big-endian
        return lines.tobytes(), 16, 0
    raise InputError(f"image: expected (H,W,3) uint8 RGB or (H,W) uint16, got {image.shape} {image.dtype}")


def _deflate(data: bytes, level: int, photo: bool) -> bytes:
    if level != 1:
        return zlib.compress(data, level)
    if isal_zlib is not None:
        return bytes(isal_zlib.compress(data, ISAL_LEVEL))
    stream = zlib.compressobj(1, zlib.DEFLATED, 15, 8, zlib.Z_HUFFMAN_ONLY if photo else zlib.Z_RLE)
    return stream.compress(data) + stream.flush()


def encode_png(image: NDArray[Any], level: int = 1) -> bytes:
    """PNG bytes of ``image``: (H,W,3) uint8 RGB or (H,W) uint16; ``level`` 0-9 (1 = the fast setting)."""
    if not 0 <= int(level) <= 9:
        raise InputError(f"PNG compression level: expected 0-9, got {level}")
    if image.ndim < 2 or image.shape[0] == 0 or image.shape[1] == 0:
        raise InputError(f"image: expected a non-empty (H,W) or (H,W,3) array, got {image.shape}")
    lines, depth, colour = _scanlines(image)
    h, w = image.shape[:2]
    header = struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0)  # deflate, adaptive filtering, no interlace
    return b"".join((SIGNATURE, _chunk(b"IHDR", header), _chunk(b"IDAT", _deflate(lines, int(level), colour == 2)),
                     _chunk(b"IEND", b"")))
