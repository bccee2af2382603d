"""Streaming time association of LiDAR scans and camera images by header stamp. Pure Python; no I/O.

Messages arrive in bag order; each is added with its header stamp and an opaque payload.
``sample_on="lidar"``: one sample per scan, with the nearest image within the tolerance; an image
serves at most one scan (the earlier). ``sample_on="camera"``: one sample per image, with the
nearest scan within the tolerance (a scan may serve several images). A sample is decided once a
partner stamped later than ``stamp + tolerance`` has arrived (or the stream ends), so the buffers
hold only the messages of about one tolerance window. Samples without a partner are counted per
reason. The default tolerance is half the scan period, the median of the first scan intervals.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusionloc.errors import InputError

SampleOn = Literal["lidar", "camera"]
PERIOD_SCANS = 5  # scans used to measure the scan period when no tolerance is given
MAX_PENDING = 64  # undecided samples held before the oldest is decided with what has arrived


@dataclass(frozen=True)
class Pair:
    """One sample: the scan and the image with their header stamps and payloads."""

    scan_stamp_ns: int
    image_stamp_ns: int
    scan: Any
    image: Any


@dataclass
class _Item:
    stamp_ns: int
    payload: Any
    used: bool = False


class StreamAssociator:
    """Pairs scans and images as they stream in; see the module docstring for the rules."""

    def __init__(self, sample_on: SampleOn = "lidar", tolerance_ns: int | None = None,
                 max_pending: int = MAX_PENDING) -> None:
        if sample_on not in ("lidar", "camera"):
            raise InputError(f"sample_on: expected 'lidar' or 'camera', got {sample_on!r}")
        if tolerance_ns is not None and tolerance_ns < 0:
            raise InputError(f"sync tolerance: expected >= 0 ns, got {tolerance_ns}")
        self.sample_on = sample_on
        self.tolerance_ns = tolerance_ns
        self.max_pending = max_pending
        self.skipped: Counter[str] = Counter()
        self._primary: deque[_Item] = deque()
        self._partner: deque[_Item] = deque()
        self._latest_partner: int | None = None
        self._latest_primary: int | None = None
        self._scan_stamps: list[int] = []

    @property
    def _reason(self) -> str:
        return "no_image_within_tolerance" if self.sample_on == "lidar" else "no_scan_within_tolerance"

    def add_scan(self, stamp_ns: int, payload: Any) -> list[Pair]:
        if self.tolerance_ns is None and len(self._scan_stamps) < PERIOD_SCANS:
            self._scan_stamps.append(int(stamp_ns))
            if len(self._scan_stamps) == PERIOD_SCANS:
                self._set_tolerance()
        return self._add(int(stamp_ns), payload, self.sample_on == "lidar")

    def add_image(self, stamp_ns: int, payload: Any) -> list[Pair]:
        return self._add(int(stamp_ns), payload, self.sample_on == "camera")

    def finish(self) -> list[Pair]:
        """Decide every remaining sample (the stream has ended)."""
        if self.tolerance_ns is None:
            if len(self._scan_stamps) < 2 and self._primary:
                raise InputError(f"scan stamps: need at least 2 scans to know the scan period, got "
                                 f"{len(self._scan_stamps)} (give a sync tolerance)")
            if self._scan_stamps:
                self._set_tolerance()
        out = []
        while self._primary:
            out.append(self._decide(self._primary.popleft()))
        return [p for p in out if p is not None]

    def _set_tolerance(self) -> None:
        intervals_ns = np.diff(np.sort(np.asarray(self._scan_stamps, dtype=np.int64))).astype(np.float64)
        period = int(np.median(intervals_ns))
        if period <= 0:
            raise InputError("scan stamps: the median interval between scans is 0 (repeated stamps)")
        self.tolerance_ns = period // 2

    def _add(self, stamp: int, payload: Any, primary: bool) -> list[Pair]:
        if primary:
            self._primary.append(_Item(stamp, payload))
            self._latest_primary = stamp if self._latest_primary is None else max(self._latest_primary, stamp)
        else:
            self._partner.append(_Item(stamp, payload))
            self._latest_partner = stamp if self._latest_partner is None else max(self._latest_partner, stamp)
        return self._drain()

    def _drain(self) -> list[Pair]:
        out: list[Pair] = []
        tol = self.tolerance_ns
        while self._primary and (len(self._primary) > self.max_pending or (
                tol is not None and self._latest_partner is not None
                and self._latest_partner > self._primary[0].stamp_ns + tol)):
            pair = self._decide(self._primary.popleft())
            if pair is not None:
                out.append(pair)
        self._prune()
        return out

    def _prune(self) -> None:
        """Drop partners no undecided or future sample can use."""
        if self.tolerance_ns is None:
            return
        if self._primary:
            horizon = min(p.stamp_ns for p in self._primary) - self.tolerance_ns
        elif self._latest_primary is not None:
            horizon = self._latest_primary - self.tolerance_ns
        else:
            return
        while self._partner and (self._partner[0].stamp_ns < horizon or len(self._partner) > self.max_pending):
            self._partner.popleft()

    def _decide(self, item: _Item) -> Pair | None:
        tol = self.tolerance_ns if self.tolerance_ns is not None else 0
        best: _Item | None = None
        for partner in self._partner:
            dt = abs(partner.stamp_ns - item.stamp_ns)
            if dt <= tol and not partner.used and (best is None or dt < abs(best.stamp_ns - item.stamp_ns)):
                best = partner
        if best is None:
            self.skipped[self._reason] += 1
            return None
        if self.sample_on == "lidar":
            best.used = True
            return Pair(item.stamp_ns, best.stamp_ns, item.payload, best.payload)
        return Pair(best.stamp_ns, item.stamp_ns, best.payload, item.payload)


@dataclass(frozen=True)
class Association:
    """Pairs sorted by image stamp: indices into the scan and image stamp arrays, and skip counts."""

    scan_index: NDArray[np.int64]
    image_index: NDArray[np.int64]
    skipped: dict[str, int]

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


def associate(scan_stamps_ns: ArrayLike, image_stamps_ns: ArrayLike, tolerance_ns: int,
              sample_on: SampleOn = "lidar") -> Association:
    """The batch form of :class:`StreamAssociator` (same rules): all stamps known, fed in time order."""
    scans = np.asarray(scan_stamps_ns, dtype=np.int64)
    images = np.asarray(image_stamps_ns, dtype=np.int64)
    stream = StreamAssociator(sample_on, tolerance_ns, max_pending=len(scans) + len(images) + 1)
    events = sorted([(int(s), 0, k) for k, s in enumerate(scans)] + [(int(s), 1, k) for k, s in enumerate(images)])
    pairs: list[Pair] = []
    for stamp, kind, k in events:
        pairs += stream.add_scan(stamp, k) if kind == 0 else stream.add_image(stamp, k)
    pairs += stream.finish()
    scan_index = np.array([p.scan for p in pairs], dtype=np.int64)
    image_index = np.array([p.image for p in pairs], dtype=np.int64)
    order = np.lexsort((scan_index, images[image_index])) if len(pairs) else np.zeros(0, dtype=np.int64)
    return Association(scan_index[order], image_index[order], dict(stream.skipped))
