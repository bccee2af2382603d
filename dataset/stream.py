"""Frames of a raw recording for online use: scan/image pairs as ``build-dataset`` pairs them (one
sample per scan, the nearest image within half the scan period), then decoded in frame order.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusionloc.dataset.associate import associate, scan_period_ns
from fusionloc.dataset.bagread import Bag
from fusionloc.dataset.deskew import point_times_ns, time_field
from fusionloc.dataset.images import decode_image
from fusionloc.dataset.pointcloud import decode_pointcloud2
from fusionloc.errors import BagError


def pair_frames(bag: Bag, lidar: str | None, image: str, tolerance_ns: int | None) -> tuple[Any, Any, Any]:
    """(scan index, image index, image stamps) of the frames, sorted by image stamp."""
    stamps: dict[str, list[int]] = {image: [], **({lidar: []} if lidar else {})}
    for conn, _, raw in bag.messages(list(stamps)):
        stamps[conn.topic].append(bag.stamp_ns(raw, conn.topic))
    image_ns = np.asarray(stamps[image], dtype=np.int64)
    if lidar is None:
        order = np.argsort(image_ns, kind="stable")
        return np.full(len(order), -1), order, image_ns[order]
    scan_ns = np.asarray(stamps[lidar], dtype=np.int64)
    tolerance = scan_period_ns(scan_ns) // 2 if tolerance_ns is None else tolerance_ns
    pairs = associate(scan_ns, image_ns, tolerance, "lidar")
    return pairs.scan_index, pairs.image_index, image_ns[pairs.image_index]


def stream_frames(bag: Bag, lidar: str | None, image: str, scan_index: Any, image_index: Any
                  ) -> Iterator[tuple[int, Any, Any]]:
    """Decoded ``(frame, rgb, points_lidar or None)`` in frame order, holding only unfinished frames."""
    by_scan: dict[int, list[int]] = {}
    for frame, s in enumerate(scan_index):
        if s >= 0:
            by_scan.setdefault(int(s), []).append(frame)
    by_image = {int(i): frame for frame, i in enumerate(image_index)}
    parts: dict[int, dict[str, Any]] = {}
    counters = {image: 0, **({lidar: 0} if lidar else {})}
    next_frame = 0
    for conn, _, raw in bag.messages(list(counters)):
        k = counters[conn.topic]
        counters[conn.topic] = k + 1
        if conn.topic == image and k in by_image:
            msg = bag.deserialize(raw, conn.msgtype, conn.topic)
            parts.setdefault(by_image[k], {})["rgb"] = decode_image(msg, f"{bag.path}: {image}")
        elif conn.topic == lidar and k in by_scan:
            msg = bag.deserialize(raw, conn.msgtype, conn.topic)
            xyz = decode_pointcloud2(msg, source=f"{bag.path}: {lidar}")["xyz"]
            for frame in by_scan[k]:
                parts.setdefault(frame, {})["scan"] = xyz
        while next_frame in parts and "rgb" in parts[next_frame] and (lidar is None or "scan" in parts[next_frame]):
            done = parts.pop(next_frame)
            yield next_frame, done["rgb"], done.get("scan")
            next_frame += 1
    if next_frame < len(image_index):
        raise BagError(f"{bag.path}: frame {next_frame} of {len(image_index)} lacks its scan or image "
                          "in the message stream")


def scan_point_times(bag_path: str | os.PathLike[str], lidar: str, scan_index: NDArray[np.int64]
                     ) -> Iterator[NDArray[np.int64] | None]:
    """Per-point stamps (ns) of each frame's scan in frame order, or None where the cloud has no time
    field; a second reader of the bag beside :func:`stream_frames`. Needs one frame per scan."""
    if np.any(np.diff(scan_index) <= 0):
        raise BagError(f"{bag_path}: {lidar}: the frames' scans are not in scan order; per-point times need one "
                       "frame per scan")
    wanted = {int(s) for s in scan_index}
    with Bag(bag_path) as bag:
        field: str | None = None
        for k, (conn, _, raw) in enumerate(bag.messages([lidar])):
            if k not in wanted:
                continue
            msg = bag.deserialize(raw, conn.msgtype, conn.topic)
            if field is None:
                field = time_field(f.name for f in msg.fields) or ""
            yield point_times_ns(decode_pointcloud2(msg, (field,))[field], bag.stamp_ns(raw, lidar)) if field else None
