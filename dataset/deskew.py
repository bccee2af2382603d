"""Motion compensation of a scan: move each point to one target time using its per-point time and a pose track.

A point measured at ``t_i`` in the LiDAR frame of that instant moves to the LiDAR frame at the
target time: ``p' = inv(T_world_lidar(t_target)) @ T_world_lidar(t_i) @ p`` with
``T_world_lidar(t) = T_world_body(t) @ T_body_lidar``. Point times are grouped into bins of
``DESKEW_BIN_NS`` before interpolating. Pure numpy; no I/O.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusionloc.calib.transforms import check_shape, invert
from fusionloc.dataset.poses import PoseTrack

DESKEW_BIN_NS = 100_000  # 0.1 ms: a VLP-16 firing sequence lasts 55 us
TIME_FIELDS = ("time", "t", "timestamp", "time_offset", "offset_time")
ABSOLUTE_SECONDS = 1e6  # float times above this are absolute (Unix) seconds, not offsets


def time_field(names: Iterable[str]) -> str | None:
    """The first of ``TIME_FIELDS`` among a cloud's field ``names``, or None."""
    present = set(names)
    return next((n for n in TIME_FIELDS if n in present), None)


def point_times_ns(values: NDArray[np.generic], scan_stamp_ns: int) -> NDArray[np.int64]:
    """Absolute per-point stamps (ns) from a time field.

    Floats are seconds (offsets from the scan stamp, or absolute when > 1e6); integers are
    nanosecond offsets from the scan stamp.
    """
    if np.issubdtype(values.dtype, np.floating):
        seconds = values.astype(np.float64)
        if len(seconds) and np.nanmax(np.abs(seconds)) > ABSOLUTE_SECONDS:
            return np.rint(seconds * 1e9).astype(np.int64)
        return scan_stamp_ns + np.rint(seconds * 1e9).astype(np.int64)
    return scan_stamp_ns + values.astype(np.int64)


def point_motions(times_ns: ArrayLike, target_ns: int, track: PoseTrack, T_body_lidar: ArrayLike,
                  tolerance_ns: int, max_gap_ns: int | None = None) -> NDArray[np.float64] | None:
    """Per point (N,4,4), the LiDAR frame at its time ``t_i`` expressed in the LiDAR frame at
    ``target_ns``: ``inv(T_world_lidar(t_target)) @ T_world_lidar(t_i)``; None when a pose is missing."""
    t = np.asarray(times_ns, dtype=np.int64)
    bins, inverse = np.unique(t // DESKEW_BIN_NS, return_inverse=True)
    query = np.append(bins * DESKEW_BIN_NS + DESKEW_BIN_NS // 2, target_ns)
    T_world_body, ok = track.interpolate(query, tolerance_ns, max_gap_ns)
    if not ok.all():
        return None
    T_world_lidar = T_world_body @ np.asarray(T_body_lidar, dtype=np.float64)
    T_target_point = invert(T_world_lidar[-1]) @ T_world_lidar[:-1]  # (B,4,4)
    return np.asarray(T_target_point[inverse.reshape(-1)], dtype=np.float64)


def apply_motions(points_lidar: NDArray[np.float64], motions: NDArray[np.float64]) -> NDArray[np.float64]:
    """Points (N,3) each moved by its own transform (N,4,4) from :func:`point_motions`."""
    return np.einsum("nij,nj->ni", motions[:, :3, :3], points_lidar) + motions[:, :3, 3]


def deskew_points(points_lidar: ArrayLike, times_ns: ArrayLike, target_ns: int, track: PoseTrack,
                  T_body_lidar: ArrayLike, tolerance_ns: int,
                  max_gap_ns: int | None = None) -> NDArray[np.float64] | None:
    """Points (N,3) moved to the LiDAR frame at ``target_ns``; None when a pose is missing."""
    P = check_shape(points_lidar, (None, 3), "points_lidar")
    t = np.asarray(times_ns, dtype=np.int64)
    if t.shape != (len(P),):
        raise ValueError(f"times_ns: expected shape ({len(P)},), got {t.shape}")
    motions = point_motions(t, target_ns, track, T_body_lidar, tolerance_ns, max_gap_ns)
    return None if motions is None else apply_motions(P, motions)
