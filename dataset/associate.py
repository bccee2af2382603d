"""Time association of LiDAR scans and camera images by header stamp. Pure numpy.

``sample_on="lidar"``: one sample per scan, with the nearest image within the tolerance (an image
claimed by several scans goes to the nearest one). ``sample_on="camera"``: one sample per image,
with the nearest scan within the tolerance. Unpaired items are counted per reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusionloc.errors import InputError

SampleOn = Literal["lidar", "camera"]


@dataclass(frozen=True)
class Association:
    """Pairs sorted by image stamp: indices into the scan and image stamp arrays, and skip counts."""

    scan_index: NDArray[np.int64]
    image_index: NDArray[np.int64]
    skipped: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.scan_index)


def scan_period_ns(scan_stamps_ns: ArrayLike) -> int:
    """Median interval between consecutive scan stamps (ns); needs at least two scans."""
    stamps = np.sort(np.asarray(scan_stamps_ns, dtype=np.int64))
    if len(stamps) < 2:
        raise InputError(f"scan stamps: need at least 2 scans to know the scan period, got {len(stamps)}")
    period = int(np.median(np.diff(stamps)))
    if period <= 0:
        raise InputError("scan stamps: the median interval between scans is 0 (repeated stamps)")
    return period


def _nearest(sorted_stamps: NDArray[np.int64], query: NDArray[np.int64]) -> NDArray[np.int64]:
    """Index (into ``sorted_stamps``) of the nearest stamp to each query."""
    right = np.clip(np.searchsorted(sorted_stamps, query), 0, len(sorted_stamps) - 1)
    left = np.clip(right - 1, 0, len(sorted_stamps) - 1)
    pick_left = np.abs(query - sorted_stamps[left]) <= np.abs(sorted_stamps[right] - query)
    return np.where(pick_left, left, right)


def associate(scan_stamps_ns: ArrayLike, image_stamps_ns: ArrayLike, tolerance_ns: int,
              sample_on: SampleOn = "lidar") -> Association:
    """Pair scans (S,) and images (I,) whose stamps differ by at most ``tolerance_ns``."""
    scans = np.asarray(scan_stamps_ns, dtype=np.int64)
    images = np.asarray(image_stamps_ns, dtype=np.int64)
    if sample_on not in ("lidar", "camera"):
        raise InputError(f"sample_on: expected 'lidar' or 'camera', got {sample_on!r}")
    empty = np.zeros(0, dtype=np.int64)
    if len(scans) == 0 or len(images) == 0:
        reason, count = ("no_image_within_tolerance", len(scans)) if sample_on == "lidar" else \
            ("no_scan_within_tolerance", len(images))
        return Association(empty, empty, {reason: count} if count else {})
    scan_order = np.argsort(scans, kind="stable")
    image_order = np.argsort(images, kind="stable")
    if sample_on == "lidar":
        near = image_order[_nearest(images[image_order], scans)]
        ok = np.abs(images[near] - scans) <= tolerance_ns
        candidates = np.flatnonzero(ok)
        # an image claimed by several scans goes to the nearest one
        dt = np.abs(images[near[candidates]] - scans[candidates])
        order = np.lexsort((dt, near[candidates]))
        sorted_images = near[candidates][order]
        first = np.ones(len(order), dtype=bool)
        first[1:] = sorted_images[1:] != sorted_images[:-1]
        scan_idx, image_idx = candidates[order][first], sorted_images[first]
        skipped = {"no_image_within_tolerance": int((~ok).sum()), "image_taken_by_nearer_scan": int((~first).sum())}
    else:
        near = scan_order[_nearest(scans[scan_order], images)]
        ok = np.abs(scans[near] - images) <= tolerance_ns
        image_idx = np.flatnonzero(ok)
        scan_idx = near[image_idx]
        skipped = {"no_scan_within_tolerance": int((~ok).sum())}
    by_time = np.lexsort((scan_idx, images[image_idx]))
    return Association(scan_idx[by_time].astype(np.int64), image_idx[by_time].astype(np.int64),
                       {k: v for k, v in skipped.items() if v})
