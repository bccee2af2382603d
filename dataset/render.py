"""Rendering one sample: decode and resize its image, project its scan into the range channel, write
``rgb/<n>.png`` and ``range/<n>.png`` (and ``range_dense/``); in threads or in worker processes.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing
import os
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from fusionloc.atomic import write_bytes_atomic
from fusionloc.calib.camera import CameraModel
from fusionloc.calib.projection import RangeMode
from fusionloc.dataset.bagread import MessageRef, deserialize_message, message_bytes
from fusionloc.dataset.deskew import deskew_points
from fusionloc.dataset.images import decode_image, resize_rgb
from fusionloc.dataset.png import encode_png
from fusionloc.dataset.poses import PoseTrack
from fusionloc.dataset.rangechannel import densify_mm, range_channel_mm
from fusionloc.errors import BagError, DatasetError

log = logging.getLogger("fusionloc.dataset.build")


@dataclass(frozen=True)
class RenderContext:
    """What every worker needs, sent once."""

    folder: Path
    camera: CameraModel
    T_cam_lidar: NDArray[np.float64]
    size_wh: tuple[int, int]
    range_mode: RangeMode
    densify: bool
    png_compression: int
    pose_tolerance_ns: int = 0
    max_pose_gap_ns: int = 0
    skip_bad_messages: bool = False  # a malformed image is a skip reason, not an error


def _init_worker() -> None:
    """A render process: one OpenCV thread, the compiled range kernel loaded before the first sample."""
    from fusionloc.calib.camera import pinhole

    cv2.setNumThreads(1)
    range_channel_mm(np.zeros((1, 3)), np.eye(4), pinhole(2, 2, 1.0, 1.0, 0.5, 0.5), (1, 1))


def _write_png(path: Path, image: NDArray[Any], level: int) -> None:
    write_bytes_atomic(path, encode_png(image, level))


@dataclass(frozen=True)
class SampleJob:
    """One sample for a renderer: the serialised image message (or where it lies in the bag) and the scan."""

    context: RenderContext
    name: str
    image: bytes | MessageRef  # a serialised sensor_msgs/Image or CompressedImage
    image_msgtype: str
    is_ros2: bool
    source: str  # "<bag>: <image topic>", for errors
    points_lidar: NDArray[np.float32]
    image_stamp_ns: int
    point_times_ns: NDArray[np.int64] | None = None  # with deskew
    track: PoseTrack | None = None  # with deskew: the poses around the scan
    T_body_lidar: NDArray[np.float64] | None = None


def sample_rgb(job: SampleJob) -> NDArray[np.uint8]:
    """The job's image decoded to RGB and resized to the stored size (checked against the intrinsics)."""
    ctx = job.context
    where = f"{job.source}: image at {job.image_stamp_ns} ns"
    rgb = decode_image(deserialize_message(message_bytes(job.image), job.image_msgtype, job.is_ros2, where), where)
    if (rgb.shape[1], rgb.shape[0]) != ctx.camera.size:
        raise DatasetError(f"{where} is {rgb.shape[1]}x{rgb.shape[0]}, intrinsics are "
                           f"{ctx.camera.width}x{ctx.camera.height}")
    return resize_rgb(rgb, ctx.size_wh)


def render_sample(job: SampleJob) -> str | None:
    """Write one sample's PNGs; returns a skip reason or None when written."""
    ctx = job.context
    try:
        rgb = sample_rgb(job)
    except BagError as err:
        if not ctx.skip_bad_messages:
            raise BagError(f"{err} (--skip-bad-messages skips malformed messages)") from err
        log.warning("%s; skipped", err)
        return "bad_image"
    points: NDArray[np.floating[Any]] = job.points_lidar
    if job.point_times_ns is not None:
        assert job.track is not None and job.T_body_lidar is not None
        moved = deskew_points(points, job.point_times_ns, job.image_stamp_ns, job.track, job.T_body_lidar,
                              ctx.pose_tolerance_ns, ctx.max_pose_gap_ns)
        if moved is None:
            return "no_pose_for_deskew"
        points = moved
    range_mm = range_channel_mm(points, ctx.T_cam_lidar, ctx.camera, ctx.size_wh, ctx.range_mode)
    _write_png(ctx.folder / "range" / job.name, range_mm, ctx.png_compression)
    if ctx.densify:
        _write_png(ctx.folder / "range_dense" / job.name, densify_mm(range_mm), ctx.png_compression)
    _write_png(ctx.folder / "rgb" / job.name, rgb, ctx.png_compression)
    return None


def render_threads() -> int:
    """Render threads of a build without worker processes: one per CPU, at most 4."""
    return max(1, min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))


class Runner:
    """Runs :func:`render_sample` in ``workers`` processes, or (0 workers) in threads of this process,
    with a bounded queue of samples in flight.

    Threads need no copies: decoding, resizing, PNG encoding and file writes release the GIL.
    Workers come from a fork server that has imported this module once (forking this process itself
    could inherit locks held by OpenCV's or numba's threads); they start when the runner is made.
    """

    def __init__(self, workers: int) -> None:
        self.pool: cf.Executor
        self.inflight: deque[tuple[Any, cf.Future[str | None]]] = deque()
        if workers > 0:
            ctx = multiprocessing.get_context("forkserver")
            ctx.set_forkserver_preload([__name__])
            self.pool = cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker)
            for _ in range(workers):  # start every worker now
                self.pool.submit(int)
        else:
            workers = render_threads()
            self.pool = cf.ThreadPoolExecutor(workers, thread_name_prefix="render")
        self.limit = 2 * workers

    def submit(self, key: Any, job: SampleJob) -> list[tuple[Any, str | None]]:
        self.inflight.append((key, self.pool.submit(render_sample, job)))
        done = []
        while len(self.inflight) >= self.limit:
            done.append(self._pop())
        return done

    def _pop(self) -> tuple[Any, str | None]:
        key, future = self.inflight.popleft()
        return key, future.result()

    def drain(self) -> list[tuple[Any, str | None]]:
        return [self._pop() for _ in range(len(self.inflight))]

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)
