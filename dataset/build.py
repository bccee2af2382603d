"""Build one split of an RGB + range dataset from ROS bags (the engine behind ``build-dataset``).

Each bag is read once, as a stream in bag order (after a look at the first messages of the sensor
topics and all of ``/tf_static``). Scans and images are paired by header stamp as they arrive
(:mod:`fusionloc.dataset.associate`); in an uncompressed ROS1 bag they stream as references into
the file (with their stamps), so only the images and scans that make samples are ever read. A pair
waits until the pose track has passed its image stamp, then gets its pose (linear + SLERP at the
image stamp), a name, and goes to a render thread (or worker process) that decodes and resizes the
image and writes ``rgb/<n>.png`` and ``range/<n>.png``. Buffers hold about one association window
and old poses are pruned, so memory does not grow with the bag.

The split is written into ``OUT/.<split>.partial`` and renamed to ``OUT/<split>`` at the end, then
the manifest and ``dataset.yaml`` are written; ``resume`` continues a partial folder.
"""

from __future__ import annotations

import concurrent.futures as cf
import datetime as _dt
import logging
import multiprocessing
import os
import shutil
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from fusionloc import __version__
from fusionloc.atomic import replace_dir, write_bytes_atomic, write_text_atomic
from fusionloc.calib.camera import CameraModel
from fusionloc.calib.formats import Calibration, calibration_to_dict
from fusionloc.calib.projection import RangeMode
from fusionloc.calib.transforms import invert, validate_transform
from fusionloc.dataset.associate import Pair, SampleOn, StreamAssociator
from fusionloc.dataset.bagread import (
    CAMERA_INFO,
    COMPRESSED_IMAGE,
    IMAGE_TYPES,
    POINTCLOUD2,
    Bag,
    MessageRef,
    deserialize_message,
    message_bytes,
)
from fusionloc.dataset.deskew import TIME_FIELDS, deskew_points, point_times_ns
from fusionloc.dataset.images import camera_from_info, decode_compressed_image, decode_image, resize_rgb
from fusionloc.dataset.layout import manifest_path, read_dataset_yaml, rgb_relpath, write_dataset_yaml, write_manifest
from fusionloc.dataset.png import encode_png
from fusionloc.dataset.pointcloud import decode_pointcloud2
from fusionloc.dataset.poses import GrowingTrack, PoseSource, PoseTrack, StaticTransforms, read_static_transforms
from fusionloc.dataset.rangechannel import MAX_RANGE_MM, densify_mm, range_channel_mm
from fusionloc.dataset.tum import write_tum
from fusionloc.errors import DatasetError, OutputExistsError

log = logging.getLogger(__name__)
DEFAULT_SIZE_WH = (455, 256)  # the paper's resize before the 224 crop
POSE_KEEP_NS = 5_000_000_000  # poses older than this before the latest sample are pruned
READ_AHEAD = 8  # messages read ahead by a thread while samples are processed
GATE_LIMIT = 16  # samples (each holding a raw image) waiting for the pose track before it is read as is
COMPOSITION = "T_world_cam(t_image) = T_world_body(t_image) @ T_body_lidar @ inv(T_cam_lidar)"


@dataclass(frozen=True)
class BuildOptions:
    """Everything that decides a split's content (saved in ``dataset.yaml``)."""

    split: str
    size_wh: tuple[int, int] | None = DEFAULT_SIZE_WH  # None = the camera's full resolution
    lidar_topic: str | None = None
    image_topic: str | None = None
    camera_info_topic: str | None = None
    pose_topic: str | None = None
    pose_parent: str | None = None
    pose_child: str | None = None
    poses_tum: str | None = None
    pose_frame: str | None = None  # the frame a TUM track or PoseStamped gives (default: the LiDAR frame)
    sample_on: SampleOn = "lidar"
    sync_tolerance_ns: int | None = None  # None = half the scan period
    pose_tolerance_ns: int = 50_000_000
    max_pose_gap_ns: int = 500_000_000
    range_mode: RangeMode = "euclidean"
    deskew: bool = False
    densify: bool = False
    png_compression: int = 1
    workers: int = 0  # render processes beside the reading one; 0 = render threads in this process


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


@dataclass
class BagReport:
    """What one bag contributed, for ``dataset.yaml``."""

    path: Path
    lidar_topic: str
    image_topic: str
    image_msgtype: str
    camera_info_topic: str | None
    lidar_frame: str
    body_frame: str
    world_frame: str
    T_body_lidar: NDArray[np.float64]
    T_body_lidar_source: str
    camera_source: str
    scans: int = 0
    images: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    frames: int = 0
    skipped: Counter[str] = field(default_factory=Counter)
    sync_tolerance_ns: int | None = None
    out_of_order: Counter[str] = field(default_factory=Counter)  # stamps earlier than their topic's previous
    _previous: dict[str, int] = field(default_factory=dict)

    def seen(self, topic: str, stamp_ns: int) -> None:
        self.first_ns = stamp_ns if self.first_ns is None else min(self.first_ns, stamp_ns)
        self.last_ns = stamp_ns if self.last_ns is None else max(self.last_ns, stamp_ns)
        if stamp_ns < self._previous.get(topic, stamp_ns):
            self.out_of_order[topic] += 1
        self._previous[topic] = stamp_ns

    def describe(self) -> dict[str, Any]:
        return {
            "path": str(self.path), "lidar_topic": self.lidar_topic, "image_topic": self.image_topic,
            "image_type": self.image_msgtype, "camera_info_topic": self.camera_info_topic,
            "camera_source": self.camera_source,
            "time_range_ns": [self.first_ns, self.last_ns] if self.first_ns is not None else [],
            "scans": self.scans, "images": self.images,
            "lidar_frame": self.lidar_frame, "body_frame": self.body_frame, "world_frame": self.world_frame,
            "T_body_lidar": np.round(self.T_body_lidar, 12).tolist(), "T_body_lidar_source": self.T_body_lidar_source,
            "sync_tolerance_s": None if self.sync_tolerance_ns is None else self.sync_tolerance_ns * 1e-9,
            "stamps_out_of_order": dict(self.out_of_order),
            "frames": self.frames, "skipped": dict(self.skipped),
        }


@dataclass
class SplitResult:
    folder: Path
    frames: int
    skipped: dict[str, int]
    extent_m: tuple[float, float]


@dataclass
class _Written:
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


def _settle(results: list[tuple[Any, str | None]], written: _Written, progress: Any) -> None:
    """Book finished samples: a worker's skip reason removes the sample and counts it."""
    for (name, report), reason in results:
        if reason is not None:
            written.drop(name)
            report.frames -= 1
            report.skipped[reason] += 1
        progress.update(1)


# --- the first look at a bag -------------------------------------------------------------------
def _first(bag: Bag, topic: str) -> Any:
    for conn, _, raw in bag.messages([topic]):
        return bag.deserialize(raw, conn.msgtype, topic)
    raise DatasetError(f"{bag.path}: topic {topic} has no messages")


def _image_size(msg: Any, msgtype: str, source: str) -> tuple[int, int]:
    if msgtype == COMPRESSED_IMAGE:
        h, w = decode_compressed_image(msg, source).shape[:2]
        return w, h
    return int(msg.width), int(msg.height)


def _body_to_lidar(body: str, lidar: str, image_frame: str, calib: Calibration, static: StaticTransforms,
                   source: str) -> tuple[NDArray[np.float64], str]:
    """``T_body_lidar`` and where it came from."""
    if body in ("", lidar):
        return np.eye(4), "identity (the pose track gives the LiDAR frame)"
    if body in (image_frame, calib.camera_frame):
        return calib.T_cam_lidar.copy(), "calibration (the pose track gives the camera frame)"
    T = static.lookup(body, lidar)
    if T is None:
        raise DatasetError(f"{source}: no /tf_static path from pose frame {body!r} to LiDAR frame {lidar!r} "
                           f"(static frames: {', '.join(static.frames) or 'none'})")
    return T, "/tf_static"


def recording_camera(bag: Bag, camera_info_topic: str | None, calib: Calibration, camera_file: CameraModel | None
                     ) -> tuple[CameraModel, str, str | None]:
    """The intrinsics of a recording and their source: a ``--camera-info`` file, else the CameraInfo
    topic, else the calibration's camera. Returns (camera, source description, topic or None)."""
    if camera_file is not None:
        return camera_file, "--camera-info file", None
    if camera_info_topic or CAMERA_INFO in bag.topics.values():
        info = bag.resolve_topic(camera_info_topic, (CAMERA_INFO,), "camera_info")
        return camera_from_info(_first(bag, info), f"{bag.path}: {info}"), f"{info} topic", info
    return calib.camera, "calibration file", None


# --- workers -----------------------------------------------------------------------------------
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
    rgb = sample_rgb(job)
    points = job.points_lidar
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


class _Runner:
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


# --- one bag, one pass ---------------------------------------------------------------------------
def _time_field(names: Sequence[str]) -> str | None:
    return next((n for n in TIME_FIELDS if n in names), None)


@dataclass
class _Ready:
    """A pair with its decoded scan, waiting for the pose track to pass its stamps."""

    pair: Pair
    points: NDArray[np.float32]
    times: NDArray[np.int64] | None
    need_ns: int  # the latest stamp its pose interpolation needs


class _BagStream:
    """The single pass over one bag: pairing, pose gating, naming and dispatch."""

    def __init__(self, bag: Bag, opts: BuildOptions, calib: Calibration, camera: CameraModel,
                 size_wh: tuple[int, int], report: BagReport, track: PoseTrack | GrowingTrack,
                 pose_source: PoseSource | None, runner: _Runner | None, context: RenderContext | None,
                 written: _Written,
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
                stamp = self.bag.stamp_ns(raw, conn.topic)
                self.report.scans += 1
                self.report.seen(conn.topic, stamp)
                self._gate(self.associator.add_scan(stamp, (raw, conn.msgtype)))
            elif conn.topic == self.report.image_topic:
                stamp = self.bag.stamp_ns(raw, conn.topic)
                self.report.images += 1
                self.report.seen(conn.topic, stamp)
                self._gate(self.associator.add_image(stamp, (raw, conn.msgtype)))
            else:
                assert self.pose_source is not None and isinstance(self.track, GrowingTrack)
                for stamp, T in self.pose_source.poses(raw):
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

    def _gate(self, pairs: list[Pair]) -> None:
        for pair in pairs:
            raw, msgtype = pair.scan
            msg = self.bag.deserialize(message_bytes(raw), msgtype, self.report.lidar_topic)
            tfield = _time_field([f.name for f in msg.fields]) if self.opts.deskew else None
            if self.opts.deskew and tfield is None:
                raise DatasetError(f"{self.source}: --deskew needs a per-point time field ({', '.join(TIME_FIELDS)});"
                                   f" fields: {', '.join(f.name for f in msg.fields)}")
            cloud = decode_pointcloud2(msg, [tfield] if tfield else [], source=self.source)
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
        _settle(self.runner.submit((name, self.report), job), self.written, self.progress)


# --- the split ---------------------------------------------------------------------------------
def extent_m(T_world_cam: NDArray[np.float64]) -> tuple[float, float]:
    """Spatial extent (x span, y span) in metres of the camera positions in the world."""
    if len(T_world_cam) == 0:
        return 0.0, 0.0
    span = np.ptp(T_world_cam[:, :2, 3], axis=0)
    return float(span[0]), float(span[1])


def _camera_dict(camera: CameraModel) -> dict[str, Any]:
    return {"model": camera.model, "width": camera.width, "height": camera.height,
            "K": [[float(v) for v in row] for row in camera.K], "distortion": [float(v) for v in camera.distortion]}


def _check_compatible(existing: dict[str, Any], calib: Calibration, camera: CameraModel, size_wh: tuple[int, int],
                      root: Path, split: str) -> None:
    """Adding a split needs the dataset's calibration, intrinsics and stored size."""
    where = root / "dataset.yaml"
    others = [s for s in (existing.get("splits") or {}) if s != split]
    if not others:
        return
    old_size = existing.get("stored_size")
    if old_size != list(size_wh):
        raise DatasetError(f"{where}: field 'stored_size' is {old_size}, this build stores {list(size_wh)} "
                           "(a dataset has one stored size)")
    old_T = np.asarray((existing.get("calibration") or {}).get("T_cam_lidar", np.full((4, 4), np.nan)), float)
    if old_T.shape != (4, 4) or not np.allclose(old_T, calib.T_cam_lidar, atol=1e-9):
        raise DatasetError(f"{where}: field 'calibration.T_cam_lidar' differs from this build's calibration "
                           "(a dataset has one calibration)")
    if existing.get("camera", {}).get("intrinsics") != _camera_dict(camera):
        raise DatasetError(f"{where}: field 'camera.intrinsics' differs from this build's intrinsics")


def _options_record(opts: BuildOptions) -> dict[str, Any]:
    data = asdict(opts)
    data["size_wh"] = list(opts.size_wh) if opts.size_wh else None
    data.pop("workers")
    return data


def _open_stream(bag: Bag, opts: BuildOptions, calib: Calibration, camera_file: CameraModel | None,
                 tum_track: PoseTrack | None) -> tuple[BagReport, CameraModel, PoseTrack | GrowingTrack,
                                                      PoseSource | None]:
    """The first look at a bag: topics, frames, intrinsics, image size, /tf_static and the pose source."""
    path = bag.path
    lidar = bag.resolve_topic(opts.lidar_topic, (POINTCLOUD2,), "lidar")
    image = bag.resolve_topic(opts.image_topic, IMAGE_TYPES, "image")
    camera, camera_source, info = recording_camera(bag, opts.camera_info_topic, calib, camera_file)
    scan_msg, image_msg = _first(bag, lidar), _first(bag, image)
    lidar_frame = str(scan_msg.header.frame_id).lstrip("/")
    image_frame = str(image_msg.header.frame_id).lstrip("/")
    image_type = bag.topics[image]
    size = _image_size(image_msg, image_type, f"{path}: {image}")
    if size != camera.size:
        raise DatasetError(f"{path}: {image} images are {size[0]}x{size[1]} but the intrinsics from the "
                           f"{camera_source} are {camera.width}x{camera.height}")
    source: PoseSource | None = None
    track: PoseTrack | GrowingTrack
    if tum_track is not None:
        track, world, body = tum_track, "world", (opts.pose_frame or lidar_frame).lstrip("/")
    else:
        if opts.pose_topic is None:
            raise DatasetError(f"{path}: no pose source: give --pose-topic or --poses FILE.tum")
        source = PoseSource(bag, opts.pose_topic, opts.pose_parent, opts.pose_child)
        if not any(source.poses(raw) for _, _, raw in bag.messages([source.topic])):
            raise source.nothing_found()
        world, body = source.parent or "world", source.child or (opts.pose_frame or lidar_frame).lstrip("/")
        track = GrowingTrack(world, body)
    static = read_static_transforms(bag)
    T_body_lidar, how = _body_to_lidar(body, lidar_frame, image_frame, calib, static, str(path))
    report = BagReport(path, lidar, image, image_type, info, lidar_frame, body, world, T_body_lidar, how,
                       camera_source)
    return report, camera, track, source


@dataclass(frozen=True)
class BagPlan:
    """The samples ``build-dataset`` makes from one bag, planned without writing them."""

    image_stamps_ns: NDArray[np.int64]  # (N,) image header stamp of each sample, in sample order
    T_world_cam: NDArray[np.float64]  # (N,4,4) the pose the dataset stores for it
    skipped: dict[str, int]

    @property
    def image_index(self) -> NDArray[np.int64]:
        """Sample -> index into ``image_stamps_ns`` (the identity: one stamp per sample)."""
        return np.arange(len(self.image_stamps_ns))


def plan_bag(path: str | os.PathLike[str], opts: BuildOptions, calib: Calibration,
             camera_file: CameraModel | None = None, tum_track: PoseTrack | None = None) -> BagPlan:
    """Stamps and stored poses of the samples of ``path``, by the same single pass as a build."""
    from tqdm import tqdm

    written = _Written()
    with Bag(path) as bag, tqdm(disable=True) as quiet:
        report, camera, track, pose_source = _open_stream(bag, opts, calib, camera_file, tum_track)
        _BagStream(bag, opts, calib, camera, opts.size_wh or camera.size, report, track, pose_source, None, None,
                   written, set(), quiet).run()
    poses = np.stack(written.T_world_cam) if written.names else np.zeros((0, 4, 4))
    return BagPlan(np.asarray(written.stamps_ns, dtype=np.int64), poses, dict(report.skipped))


def build_split(bags: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str], opts: BuildOptions,
                calib: Calibration, *, calibration_source: str = "", camera_file: CameraModel | None = None,
                tum_track: PoseTrack | None = None, overwrite: bool = False, resume: bool = False,
                progress: bool = True) -> SplitResult:
    """Build ``OUT/<split>`` from ``bags``; see the module docstring for the layout and safety rules."""
    from tqdm import tqdm

    root = Path(out)
    final = root / opts.split
    if not opts.split or "/" in opts.split or opts.split.startswith("."):
        raise DatasetError(f"split name {opts.split!r}: expected a plain folder name")
    if (final.exists() or manifest_path(root, opts.split).exists()) and not overwrite:
        raise OutputExistsError(f"{final}: split {opts.split!r} exists (pass --overwrite to rebuild it)")
    validate_transform(calib.T_cam_lidar, "T_cam_lidar")
    existing = read_dataset_yaml(root) if (root / "dataset.yaml").is_file() else {}
    partial = root / f".{opts.split}.partial"
    written = _Written()
    reports: list[BagReport] = []
    context: RenderContext | None = None
    camera: CameraModel | None = None
    size_wh = opts.size_wh
    runner = _Runner(opts.workers)
    try:
        with tqdm(unit="frame", desc=f"build {opts.split}", disable=not progress) as bar:
            for path in bags:
                with Bag(path) as bag:
                    report, bag_camera, track, pose_source = _open_stream(bag, opts, calib, camera_file, tum_track)
                    if camera is None:  # intrinsics and stored size come from the first bag
                        camera, size_wh = bag_camera, opts.size_wh or bag_camera.size
                        _check_compatible(existing, calib, camera, size_wh, root, opts.split)
                        done = _prepare_partial(partial, opts, bags, calib, resume)
                        context = RenderContext(partial, camera, calib.T_cam_lidar, size_wh, opts.range_mode,
                                                opts.densify, opts.png_compression, opts.pose_tolerance_ns,
                                                opts.max_pose_gap_ns)
                    elif bag_camera.size != camera.size or not np.allclose(bag_camera.K, camera.K):
                        raise DatasetError(f"{bag.path}: intrinsics differ from {bags[0]} (one split, one camera)")
                    assert context is not None and size_wh is not None
                    primary = report.lidar_topic if opts.sample_on == "lidar" else report.image_topic
                    bar.total = (bar.total or 0) + bag.message_count(primary)
                    bar.refresh()
                    _BagStream(bag, opts, calib, camera, size_wh, report, track, pose_source, runner, context,
                               written, done, bar).run()
                reports.append(report)
            _settle(runner.drain(), written, bar)
    finally:
        runner.close()
    assert camera is not None and size_wh is not None
    skipped: Counter[str] = Counter()
    for report in reports:
        skipped.update(report.skipped)
    if not written.names:
        raise DatasetError(f"split {opts.split!r}: no sample was written (skipped: {dict(skipped) or 'none'})")
    poses = np.stack(written.T_world_cam)
    write_tum(partial / "poses.tum", np.asarray(written.stamps_ns, dtype=np.int64), poses,
              comment=f"fusionloc {opts.split}: camera optical frame in the world at image header stamps")
    (partial / "build.yaml").unlink()
    replace_dir(partial, final)
    write_manifest(root, opts.split, [rgb_relpath(opts.split, n) for n in written.names], poses)
    span = extent_m(poses)
    _update_dataset_yaml(root, existing, opts, calib, calibration_source, camera, reports, size_wh,
                         len(written.names), dict(skipped), span)
    return SplitResult(final, len(written.names), dict(skipped), span)


def _prepare_partial(partial: Path, opts: BuildOptions, bags: Sequence[str | os.PathLike[str]],
                     calib: Calibration, resume: bool) -> set[str]:
    """Create (or, resuming, check) the partial split folder; returns the samples already written."""
    record = {"options": _options_record(opts), "bags": [str(Path(b).resolve()) for b in bags],
              "T_cam_lidar": np.round(calib.T_cam_lidar, 12).tolist()}
    if partial.exists() and resume:
        try:
            previous = yaml.safe_load((partial / "build.yaml").read_text(encoding="utf-8"))
        except (OSError, yaml.YAMLError):
            previous = None
        if previous != record:
            raise DatasetError(f"{partial}: cannot resume, it was started with other bags or options "
                               "(run without --resume to start over)")
    elif partial.exists():
        log.info("%s: discarding an unfinished build (use --resume to continue it)", partial)
        shutil.rmtree(partial)
    for sub in ("rgb", "range") + (("range_dense",) if opts.densify else ()):
        (partial / sub).mkdir(parents=True, exist_ok=True)
    write_text_atomic(partial / "build.yaml", yaml.safe_dump(record, sort_keys=False))
    return _finished_names(partial, opts.densify)


def _finished_names(partial: Path, densify: bool) -> set[str]:
    names = {p.name for p in (partial / "rgb").glob("*.png")} & {p.name for p in (partial / "range").glob("*.png")}
    if densify:
        names &= {p.name for p in (partial / "range_dense").glob("*.png")}
    return names


def _update_dataset_yaml(root: Path, existing: dict[str, Any], opts: BuildOptions, calib: Calibration,
                         calibration_source: str, camera: CameraModel, plans: list[BagReport],
                         size_wh: tuple[int, int], frames: int, skipped: dict[str, int],
                         span: tuple[float, float]) -> None:
    stored = camera.scaled(*size_wh)
    data: dict[str, Any] = {
        "fusionloc_dataset": 1,
        "tool": {"name": "build-dataset", "version": __version__},
        "calibration": {"source": calibration_source, **calibration_to_dict(calib)},
        "camera": {"source": plans[0].camera_source, "intrinsics": _camera_dict(camera),
                   "stored_intrinsics": _camera_dict(stored)},
        "stored_size": list(size_wh),
        "rgb": {"folder": "<split>/rgb", "format": "8-bit RGB PNG of the raw (distorted) image",
                "resize": "fusionloc.dataset.images.resize_rgb: INTER_AREA by the largest integer factor, "
                          "then INTER_LINEAR to the stored size"},
        "range": {"folder": "<split>/range", "format": "uint16 PNG", "unit": "mm", "empty": 0,
                  "mode": opts.range_mode, "max_m": MAX_RANGE_MM / 1000.0,
                  "projection": "full-resolution camera model with distortion and z-buffer, then the nearest "
                                "return per stored pixel (pixel centre floor((c + 0.5) * W_out / W))",
                  "deskew": opts.deskew},
        "pose": {"frame": "camera optical (x right, y down, z forward) in the world frame",
                 "composition": COMPOSITION,
                 "interpolation": "at the image header stamp: linear translation, SLERP rotation; never "
                                  "extrapolated beyond pose_tolerance_s, no interpolation across gaps longer "
                                  "than max_pose_gap_s",
                 "manifest": "dataset_<split>.txt: <split>/rgb/<n>.png X Y Z W P Q R (metres, quaternion w first)",
                 "tum": "<split>/poses.tum: t tx ty tz qx qy qz qw at image header stamps"},
        "splits": dict(existing.get("splits") or {}),
    }
    if opts.densify:
        data["range_dense"] = {"folder": "<split>/range_dense", "format": "uint16 PNG mm, 0 = still empty",
                               "fill": "empty pixels take the minimum range of their 5x5 neighbourhood "
                                       "(grey erosion of non-empty pixels); returns are kept"}
    split_options = _options_record(opts)
    split_options["sync_tolerance_s"] = None if opts.sync_tolerance_ns is None else opts.sync_tolerance_ns * 1e-9
    data["splits"][opts.split] = {
        "frames": frames, "skipped": skipped, "extent_m": [round(span[0], 3), round(span[1], 3)],
        "created": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        "options": split_options,
        "pose_tolerance_s": opts.pose_tolerance_ns * 1e-9, "max_pose_gap_s": opts.max_pose_gap_ns * 1e-9,
        "association": {"sample_on": opts.sample_on,
                         "rule": "lidar: one sample per scan with the nearest image within the tolerance, an image "
                                 "serving at most one scan; camera: one sample per image with the nearest scan "
                                 "within the tolerance (default: half the median scan period)"},
        "bags": [p.describe() for p in plans],
    }
    write_dataset_yaml(root, data)
