"""The single pass over one bag of a build: scans and images paired by header stamp as they arrive
(:mod:`fusionloc.dataset.associate`), each pair held until the pose track has passed its stamps,
given its pose (linear + SLERP at the image stamp) and a name, and sent to a renderer.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.formats import Calibration
from fusionloc.calib.transforms import invert
from fusionloc.dataset.associate import Pair, StreamAssociator
from fusionloc.dataset.bagread import Bag, MessageRef, message_bytes
from fusionloc.dataset.deskew import TIME_FIELDS, point_times_ns, time_field
from fusionloc.dataset.options import BuildOptions
from fusionloc.dataset.pointcloud import decode_pointcloud2
from fusionloc.dataset.poses import GrowingTrack, PoseSource, PoseTrack
from fusionloc.dataset.probe import BagReport
from fusionloc.dataset.render import RenderContext, Runner, SampleJob
from fusionloc.errors import BagError, DatasetError

log = logging.getLogger("fusionloc.dataset.build")

POSE_KEEP_NS = 5_000_000_000  # poses older than this before the latest sample are pruned
READ_AHEAD = 8  # messages read ahead by a thread while samples are processed
GATE_LIMIT = 16  # samples (each holding a raw image) waiting for the pose track before it is read as is


@dataclass
class Written:
    """The samples of a split, in name order; names are never reused within a build."""

    names: list[str] = field(default_factory=list)
    stamps_ns: list[int] = field(default_factory=list)
    T_world_cam: list[NDArray[np.float64]] = field(default_factory=list)
    next_index: int = 0

    def reserve(self, stamp_ns: int, T_world_cam: NDArray[np.float64]) -> str:
        name = f"{self.next_index:06d}.png"
        self.next_index += 1
        self.names.append(name)
        self.stamps_ns.append(stamp_ns)
        self.T_world_cam.append(T_world_cam)
        return name

    def drop(self, name: str) -> None:
        i = self.names.index(name)
        for column in (self.names, self.stamps_ns, self.T_world_cam):
            del column[i]


BAD_MESSAGES = ("bad_scan", "bad_image", "bad_pose")  # skip reasons of malformed messages


def check_bad_messages(report: BagReport, limit: int) -> None:
    """Fail once a bag has more malformed messages than ``limit`` (``--max-bad-messages``)."""
    bad = {k: report.skipped[k] for k in BAD_MESSAGES if report.skipped[k]}
    if sum(bad.values()) > limit:
        counts = ", ".join(f"{k} {v}" for k, v in bad.items())
        raise DatasetError(f"{report.path}: {sum(bad.values())} malformed messages ({counts}), more than "
                           f"--max-bad-messages {limit}")


def settle(results: list[tuple[Any, str | None]], written: Written, progress: Any, bad_limit: int) -> None:
    """Book finished samples: a worker's skip reason removes the sample and counts it."""
    for (name, report), reason in results:
        if reason is not None:
            written.drop(name)
            report.frames -= 1
            report.skipped[reason] += 1
            check_bad_messages(report, bad_limit)
        progress.update(1)


@dataclass
class _Ready:
    """A pair with its decoded scan, waiting for the pose track to pass its stamps."""

    pair: Pair
    points: NDArray[np.float32]
    times: NDArray[np.int64] | None
    need_ns: int  # the latest stamp its pose interpolation needs


class BagPass:
    """The single pass over one bag: pairing, pose gating, naming and dispatch."""

    def __init__(self, bag: Bag, opts: BuildOptions, calib: Calibration, camera: CameraModel,
                 size_wh: tuple[int, int], report: BagReport, track: PoseTrack | GrowingTrack,
                 pose_source: PoseSource | None, runner: Runner | None, context: RenderContext | None,
                 written: Written,
                 done: set[str], progress: Any) -> None:
        self.bag, self.opts, self.calib, self.camera, self.size_wh = bag, opts, calib, camera, size_wh
        self.context = context
        self.report, self.track, self.pose_source, self.runner = report, track, pose_source, runner
        self.written, self.done, self.progress = written, done, progress
        self.associator = StreamAssociator(opts.sample_on, opts.sync_tolerance_ns)
        self.waiting: deque[_Ready] = deque()
        self.T_body_cam = report.T_body_lidar @ invert(calib.T_cam_lidar)
        self.source = f"{bag.path}: {report.lidar_topic}"

    # pairing ----------------------------------------------------------------------------------
    def run(self) -> None:
        topics = [self.report.lidar_topic, self.report.image_topic]
        if self.pose_source is not None:
            topics.append(self.pose_source.topic)
        refs = (self.report.lidar_topic, self.report.image_topic)
        for conn, _, raw in self.bag.messages(topics, prefetch=READ_AHEAD, refs=refs):
            if conn.topic == self.report.lidar_topic:
                self.report.scans += 1
                stamp = self._stamp(raw, conn.topic, "bad_scan")
                if stamp is not None:
                    self._gate(self.associator.add_scan(stamp, (raw, conn.msgtype)))
            elif conn.topic == self.report.image_topic:
                self.report.images += 1
                stamp = self._stamp(raw, conn.topic, "bad_image")
                if stamp is not None:
                    self._gate(self.associator.add_image(stamp, (raw, conn.msgtype)))
            else:
                assert self.pose_source is not None and isinstance(self.track, GrowingTrack)
                try:
                    poses = self.pose_source.poses(message_bytes(raw))
                except BagError as err:
                    self._bad("bad_pose", err, count=False)
                    continue
                for stamp, T in poses:
                    self.track.append(stamp, T)
                self._release(final=False)
        self._gate(self.associator.finish())
        self._release(final=True)
        if isinstance(self.track, GrowingTrack) and len(self.track) == 0 and self.pose_source is not None:
            raise self.pose_source.nothing_found()
        self.report.skipped.update(self.associator.skipped)
        self.report.sync_tolerance_ns = self.associator.tolerance_ns
        for topic, count in self.report.out_of_order.items():
            log.warning("%s: %s: %d header stamps earlier than the previous one", self.bag.path, topic, count)

    def _stamp(self, raw: bytes | MessageRef, topic: str, reason: str) -> int | None:
        """The header stamp of a scan or image message, or None for a malformed one (skipped)."""
        try:
            stamp = self.bag.stamp_ns(raw, topic)
        except BagError as err:
            self._bad(reason, err)
            return None
        self.report.seen(topic, stamp)
        return stamp

    def _bad(self, reason: str, err: BagError, count: bool = True) -> None:
        """A malformed message: the build fails, or with --skip-bad-messages it is skipped and counted."""
        if not self.opts.max_bad_messages:
            raise BagError(f"{err} (--skip-bad-messages skips malformed messages)") from err
        log.warning("%s; skipped", err)
        self.report.skipped[reason] += 1
        if count:
            self.progress.update(1)
        check_bad_messages(self.report, self.opts.max_bad_messages)

    def _scan(self, pair: Pair) -> tuple[dict[str, NDArray[Any]], str | None] | None:
        """The decoded scan of a pair and its time field (with --deskew), or None for a malformed one."""
        raw, msgtype = pair.scan
        try:
            msg = self.bag.deserialize(message_bytes(raw), msgtype, self.report.lidar_topic)
            tfield = time_field(f.name for f in msg.fields) if self.opts.deskew else None
            if self.opts.deskew and tfield is None:
                raise DatasetError(f"{self.source}: --deskew needs a per-point time field ({', '.join(TIME_FIELDS)});"
                                   f" fields: {', '.join(f.name for f in msg.fields)}")
            return decode_pointcloud2(msg, [tfield] if tfield else [], source=self.source), tfield
        except BagError as err:
            self._bad("bad_scan", err)
            return None

    def _gate(self, pairs: list[Pair]) -> None:
        for pair in pairs:
            decoded = self._scan(pair)
            if decoded is None:
                continue
            cloud, tfield = decoded
            if len(cloud["xyz"]) == 0:
                self._skip("empty_scan")
                continue
            times = point_times_ns(cloud[tfield], pair.scan_stamp_ns) if tfield else None
            need = pair.image_stamp_ns if times is None else max(pair.image_stamp_ns, int(times.max()))
            self.waiting.append(_Ready(pair, cloud["xyz"].astype(np.float32), times, need))
        self._release(final=False)

    # poses and dispatch -------------------------------------------------------------------------
    def _release(self, final: bool) -> None:
        latest = self.track.latest_ns if isinstance(self.track, GrowingTrack) else None
        emitted = False
        while self.waiting:
            head = self.waiting[0]
            complete = not isinstance(self.track, GrowingTrack) or final
            if not complete and len(self.waiting) <= GATE_LIMIT and (latest is None or latest < head.need_ns):
                break
            self.waiting.popleft()
            self._emit(head)
            emitted = True
        if emitted and isinstance(self.track, GrowingTrack) and self.written.stamps_ns:  # not at every pose
            self.track.prune_before(self.written.stamps_ns[-1] - POSE_KEEP_NS)

    def _skip(self, reason: str) -> None:
        self.report.skipped[reason] += 1
        self.progress.update(1)

    def _emit(self, ready: _Ready) -> None:
        pair, opts = ready.pair, self.opts
        lo = pair.image_stamp_ns if ready.times is None else min(pair.image_stamp_ns, int(ready.times.min()))
        window = self.track.window(lo, ready.need_ns)
        if window is None:
            self._skip("no_pose_within_tolerance")
            return
        T_world_body, ok = window.interpolate([pair.image_stamp_ns], opts.pose_tolerance_ns, opts.max_pose_gap_ns)
        if not ok[0]:
            self._skip("no_pose_within_tolerance")
            return
        name = self.written.reserve(pair.image_stamp_ns, T_world_body[0] @ self.T_body_cam)
        self.report.frames += 1
        if name in self.done or self.runner is None:  # already written, or planning only
            self.progress.update(1)
            return
        raw, msgtype = pair.image
        assert self.context is not None
        job = SampleJob(self.context, name, raw, msgtype, self.bag.is_ros2,
                        f"{self.bag.path}: {self.report.image_topic}", ready.points, pair.image_stamp_ns, ready.times,
                        window if ready.times is not None else None,
                        self.report.T_body_lidar if ready.times is not None else None)
        settle(self.runner.submit((name, self.report), job), self.written, self.progress, self.opts.max_bad_messages)
