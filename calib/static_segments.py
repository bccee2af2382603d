"""Still intervals of a calibration sweep: runs of consecutive scans in which nothing moved.

Scan k is still when almost every point within ``max_range_m`` has a neighbour in scan k-1 within
``move_tol_m`` plus ``move_tol_rel`` of its range (the beams spread with range; SciPy KD-tree on a
subsample); a run of at least ``min_scans`` still scans is one segment,
whose scans are accumulated and paired with the image nearest in time. Pure numpy/scipy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from fusionloc.calib.frames import CameraImage, LidarScan
from fusionloc.errors import CalibrationError


@dataclass(frozen=True)
class StaticConfig:
    """Motion test between scans, minimum run length, and the largest image-scan time gap."""

    move_tol_m: float = 0.2
    move_tol_rel: float = 0.03
    max_range_m: float = 15.0
    max_moved_points: int = 15
    subsample: int = 4
    min_scans: int = 3
    max_image_gap_s: float = 0.06


@dataclass(frozen=True)
class StaticSegment:
    """Scans ``[start, stop)`` of one still interval and the index of its image (gap in ns)."""

    start: int
    stop: int
    image: int
    gap_ns: int


def moved_points(previous: LidarScan, current: LidarScan, config: StaticConfig) -> int:
    """Points of ``current`` (subsampled, within ``max_range_m``) with no point of ``previous`` within
    ``move_tol_m + move_tol_rel * range``."""
    tree = cKDTree(previous.points_lidar)
    query = current.points_lidar[:: config.subsample]
    r = np.linalg.norm(query, axis=1)
    query, r = query[r <= config.max_range_m], r[r <= config.max_range_m]
    bound = config.move_tol_m + config.move_tol_rel * config.max_range_m
    dist, _ = tree.query(query, k=1, distance_upper_bound=bound)
    return int((dist > config.move_tol_m + config.move_tol_rel * r).sum())


def still_runs(scans: list[LidarScan], config: StaticConfig | None = None) -> list[tuple[int, int]]:
    """Runs ``[start, stop)`` of at least ``min_scans`` scans with no motion between neighbours."""
    cfg = config or StaticConfig()
    runs, start = [], 0
    for k in range(1, len(scans) + 1):
        boundary = k == len(scans) or moved_points(scans[k - 1], scans[k], cfg) > cfg.max_moved_points
        if boundary:
            if k - start >= cfg.min_scans:
                runs.append((start, k))
            start = k
    return runs


def pair_images(runs: list[tuple[int, int]], scans: list[LidarScan], images: list[CameraImage],
                config: StaticConfig | None = None) -> list[StaticSegment]:
    """Pair each run with the image nearest to its middle scan; raise :class:`CalibrationError`
    when that image is further than ``max_image_gap_s`` from every scan of the run."""
    cfg = config or StaticConfig()
    stamps = np.array([img.stamp_ns for img in images], dtype=np.int64)
    out = []
    for start, stop in runs:
        scan_stamps = np.array([s.stamp_ns for s in scans[start:stop]], dtype=np.int64)
        middle = scan_stamps[len(scan_stamps) // 2]
        inside = np.flatnonzero((stamps >= scan_stamps[0]) & (stamps <= scan_stamps[-1]))
        pool = inside if len(inside) else np.arange(len(stamps))
        best = int(pool[np.argmin(np.abs(stamps[pool] - middle))])
        gap = int(np.abs(scan_stamps - stamps[best]).min())
        if gap > cfg.max_image_gap_s * 1e9:
            raise CalibrationError(f"still interval of scans {start}-{stop - 1}: the nearest image is "
                                   f"{gap / 1e6:.0f} ms from its scans (more than {cfg.max_image_gap_s * 1e3:.0f} ms)")
        out.append(StaticSegment(start, stop, best, gap))
    return out


def static_segments(scans: list[LidarScan], images: list[CameraImage],
                    config: StaticConfig | None = None) -> list[StaticSegment]:
    """Still intervals of the sweep, each paired with its image."""
    if not scans or not images:
        raise CalibrationError("static segments: need LiDAR scans and camera images")
    return pair_images(still_runs(scans, config), scans, images, config)
