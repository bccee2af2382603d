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


def _xyz_view(msg: Any, dtype: np.dtype[Any], source: str) -> NDArray[Any]:
    """(H*W,3) view of x, y, z: one strided view when they are consecutive, else a stacked copy."""
    missing = [n for n in ("x", "y", "z") if n not in (dtype.names or ())]
    if missing:
        raise BagError(f"{_where(source)}PointCloud2 has no {'/'.join(missing)} field "
                       f"(fields: {', '.join(dtype.names or ()) or 'none'})")
    fx, fy, fz = (dtype.fields[n] for n in ("x", "y", "z"))  # type: ignore[index]
    base = fx[0]
    h, w = int(msg.height), int(msg.width)
    size = base.itemsize
    consecutive = fy[1] == fx[1] + size and fz[1] == fx[1] + 2 * size
    if fy[0] == base and fz[0] == base and consecutive and not base.shape:
        data = np.asarray(msg.data, dtype=np.uint8)
        view = np.ndarray((h, w, 3), dtype=base, buffer=data, offset=fx[1],
                          strides=(int(msg.row_step), int(msg.point_step), base.itemsize))
        return view.reshape(-1, 3)
    points = pointcloud2_view(msg, source)
    return np.stack([points["x"], points["y"], points["z"]], axis=1)


def decode_pointcloud2(msg: Any, fields: Collection[str] = (), *,
                       source: str = "") -> dict[str, NDArray[Any]]:
    """Finite points of ``msg``: ``{"xyz": (N,3) float64, "index": (N,) int64, <field>: (N,) ...}``.

    ``index`` is each kept point's row-major position in the (organized) cloud; every name in
    ``fields`` is returned in its native dtype (native byte order). Raises :class:`BagError` when x,
    y or z (or a requested field) is missing or the data is shorter than the header says.
    """
    dtype = pointcloud2_dtype(msg, source)
    _check_size(msg, source)
    absent = [n for n in fields if n not in (dtype.names or ())]
    if absent:
        raise BagError(f"{_where(source)}PointCloud2 has no {', '.join(absent)} field "
                       f"(fields: {', '.join(dtype.names or ())})")
    h, w = int(msg.height), int(msg.width)
    if h * w == 0:
        out: dict[str, NDArray[Any]] = {"xyz": np.zeros((0, 3)), "index": np.zeros(0, dtype=np.int64)}
        out.update({n: np.zeros(0, dtype=dtype.fields[n][0].newbyteorder("=")) for n in fields})  # type: ignore[index]
        return out
    xyz = _xyz_view(msg, dtype, source)
    finite = np.isfinite(xyz).all(axis=1)
    index = np.flatnonzero(finite)
    out = {"xyz": xyz[index].astype(np.float64), "index": index}
    if fields:
        points = pointcloud2_view(msg, source)
        for n in fields:
            column = points[n][index]
            out[n] = column.astype(column.dtype.newbyteorder("="), copy=False)
    return out
