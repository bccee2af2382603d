"""Decode ``sensor_msgs/PointCloud2`` zero-copy with numpy dtypes built from the message's fields.

Any field layout: offsets and datatypes from ``fields``, ``point_step`` padding, ``row_step``
padding of organized clouds, ``is_bigendian``. Points whose x, y or z is NaN or inf are dropped.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusionloc.errors import BagError

# sensor_msgs/PointField datatype -> numpy type code
POINTFIELD_NUMPY = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def _where(source: str) -> str:
    return f"{source}: " if source else ""


def pointcloud2_dtype(msg: Any, source: str = "") -> np.dtype[Any]:
    """Structured dtype (itemsize ``point_step``) of one point of ``msg``, in its byte order."""
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in POINTFIELD_NUMPY:
            raise BagError(f"{_where(source)}PointCloud2 field {f.name!r}: unknown datatype {f.datatype}")
        if f.name in names:
            continue  # duplicate names (seen in some drivers' padding fields): the first wins
        code = order + POINTFIELD_NUMPY[f.datatype]
        names.append(f.name)
        formats.append(code if f.count <= 1 else (code, (int(f.count),)))
        offsets.append(int(f.offset))
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                         "itemsize": int(msg.point_step)})
    except ValueError as err:
        raise BagError(f"{_where(source)}PointCloud2 fields {names} do not fit point_step {msg.point_step} "
                       f"({err})") from err


def _check_size(msg: Any, source: str) -> None:
    h, w = int(msg.height), int(msg.width)
    if min(h, w, int(msg.point_step), int(msg.row_step)) < 0:
        raise BagError(f"{_where(source)}PointCloud2 height {h}, width {w}, point_step {msg.point_step} and "
                       f"row_step {msg.row_step}: expected values >= 0")
    need = int(msg.row_step) * (h - 1) + int(msg.point_step) * w if h else 0
    if int(msg.row_step) < int(msg.point_step) * int(msg.width) or len(msg.data) < need:
        raise BagError(f"{_where(source)}PointCloud2 data holds {len(msg.data)} bytes, expected "
                       f"{msg.height} rows of row_step {msg.row_step} >= width {msg.width} x point_step "
                       f"{msg.point_step}")


def pointcloud2_view(msg: Any, source: str = "") -> NDArray[Any]:
    """Zero-copy structured view (height*width,) of every point of ``msg`` (NaN points included)."""
    dtype = pointcloud2_dtype(msg, source)
    _check_size(msg, source)
    data = np.asarray(msg.data, dtype=np.uint8)
    h, w = int(msg.height), int(msg.width)
    if h == 0 or w == 0:
        return np.zeros(0, dtype=dtype)
    view = np.ndarray((h, w), dtype=dtype, buffer=data, strides=(int(msg.row_step), int(msg.point_step)))
    return view.reshape(-1) if h == 1 or int(msg.row_step) == w * int(msg.point_step) else view.ravel()


def decode_pointcloud2(msg: Any, fields: Collection[str] = (), *,
                       source: str = "") -> dict[str, NDArray[Any]]:
    """Finite points of ``msg``: ``{"xyz": (N,3) float64, "index": (N,) int64, <field>: (N,) ...}``.

    ``index`` is each kept point's row-major position in the (organized) cloud; every name in
    ``fields`` is returned in its native dtype (native byte order). A point is kept when
    ``x + y + z`` is finite (NaN and inf propagate through the sum). Columns are read through one
    zero-copy strided view and copied once, with the mask. Raises :class:`BagError` when x, y or z
    (or a requested field) is missing or the data is shorter than the header says.
    """
    points = pointcloud2_view(msg, source)
    names = points.dtype.names or ()
    missing = [n for n in ("x", "y", "z") if n not in names]
    if missing:
        raise BagError(f"{_where(source)}PointCloud2 has no {'/'.join(missing)} field "
                       f"(fields: {', '.join(names) or 'none'})")
    absent = [n for n in fields if n not in names]
    if absent:
        raise BagError(f"{_where(source)}PointCloud2 has no {', '.join(absent)} field (fields: {', '.join(names)})")
    columns = [points[n] for n in ("x", "y", "z")]
    if any(c.ndim != 1 for c in columns):
        raise BagError(f"{_where(source)}PointCloud2 x, y and z must be single values (count 1)")
    with np.errstate(invalid="ignore", over="ignore"):
        finite = np.isfinite(columns[0] + columns[1] + columns[2])
    everything = bool(finite.all())
    xyz = np.empty((int(np.count_nonzero(finite)), 3))
    for i, column in enumerate(columns):
        xyz[:, i] = column if everything else column[finite]
    out: dict[str, NDArray[Any]] = {"xyz": xyz, "index": np.flatnonzero(finite)}
    for n in fields:
        column = points[n] if everything else points[n][finite]
        out[n] = column.astype(column.dtype.newbyteorder("="), copy=everything or not column.dtype.isnative)
    return out
