"""Build one split of an RGB + range dataset from ROS bags (the engine behind ``build-dataset``).

Two streaming passes per bag. Pass 1 reads only header stamps of scans and images (peeked from the
raw bytes), the first CameraInfo, the pose track and ``/tf_static``; association and pose
interpolation then decide every sample and its name before any pixel is decoded. Pass 2 streams
scans and images again, pairs them in a bounded buffer and hands each sample to a worker process
that writes ``rgb/<n>.png`` and ``range/<n>.png``. Memory does not grow with the bag.

The split is written into ``OUT/.<split>.partial`` and renamed to ``OUT/<split>`` at the end, then
the manifest and ``dataset.yaml`` are written; ``resume`` continues a partial folder.
"""

from __future__ import annotations

import concurrent.futures as cf
import datetime as _dt
import logging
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
from fusionloc.atomic import write_bytes_atomic, write_text_atomic
from fusionloc.calib.camera import CameraModel
from fusionloc.calib.formats import Calibration, calibration_to_dict
from fusionloc.calib.projection import RangeMode
from fusionloc.calib.transforms import invert, validate_transform
from fusionloc.dataset.associate import SampleOn, associate, scan_period_ns
from fusionloc.dataset.bagread import CAMERA_INFO, COMPRESSED_IMAGE, IMAGE_TYPES, POINTCLOUD2, Bag
from fusionloc.dataset.deskew import TIME_FIELDS, deskew_points, point_times_ns
from fusionloc.dataset.images import (
    camera_from_info,
    decode_compressed_bytes,
    decode_compressed_image,
    decode_raw_image,
    resize_rgb,
)
from fusionloc.dataset.layout import manifest_path, read_dataset_yaml, rgb_relpath, write_dataset_yaml, write_manifest
from fusionloc.dataset.pointcloud import decode_pointcloud2
from fusionloc.dataset.poses import PoseTrack, StaticTransforms, read_pose_track, read_static_transforms
from fusionloc.dataset.rangechannel import MAX_RANGE_MM, densify_mm, range_channel_mm
from fusionloc.dataset.tum import write_tum
from fusionloc.errors import DatasetError, OutputExistsError

log = logging.getLogger(__name__)
DEFAULT_SIZE_WH = (455, 256)  # the paper's resize before the 224 crop
PENDING_LIMIT = 256  # half-paired samples held while streaming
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
    pose_frame: str | None = None  # the frame a TUM track gives (default: the LiDAR frame)
    sample_on: SampleOn = "lidar"
    sync_tolerance_ns: int | None = None  # None = half the scan period
    pose_tolerance_ns: int = 50_000_000
    max_pose_gap_ns: int = 500_000_000
    range_mode: RangeMode = "euclidean"
    deskew: bool = False
    densify: bool = False
    png_compression: int = 1
    workers: int = 1


@dataclass
class BagPlan:
    """Pass-1 result for one bag: topics, stamps and the samples it contributes."""

    path: Path
    lidar_topic: str
    image_topic: str
    image_msgtype: str
    camera_info_topic: str | None
    scan_stamps_ns: NDArray[np.int64]
    image_stamps_ns: NDArray[np.int64]
    lidar_frame: str
    body_frame: str
    world_frame: str
    T_body_lidar: NDArray[np.float64]
    T_body_lidar_source: str
    track: PoseTrack
    scan_index: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    image_index: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    T_world_cam: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 4, 4)))
    names: list[str] = field(default_factory=list)
    skipped: Counter[str] = field(default_factory=Counter)
    camera: CameraModel | None = None
    camera_source: str = ""

    def describe(self) -> dict[str, Any]:
        stamps = np.concatenate([self.scan_stamps_ns, self.image_stamps_ns])
        return {
            "path": str(self.path), "lidar_topic": self.lidar_topic, "image_topic": self.image_topic,
            "image_type": self.image_msgtype, "camera_info_topic": self.camera_info_topic,
            "time_range_ns": [int(stamps.min()), int(stamps.max())] if len(stamps) else [],
            "scans": len(self.scan_stamps_ns), "images": len(self.image_stamps_ns),
            "lidar_frame": self.lidar_frame, "body_frame": self.body_frame, "world_frame": self.world_frame,
            "T_body_lidar": np.round(self.T_body_lidar, 12).tolist(), "T_body_lidar_source": self.T_body_lidar_source,
            "samples_planned": len(self.names), "skipped": dict(self.skipped),
        }


@dataclass(frozen=True)
class RenderContext:
    """What every worker needs, sent once per bag."""

    folder: Path
    camera: CameraModel
    T_cam_lidar: NDArray[np.float64]
    size_wh: tuple[int, int]
    range_mode: RangeMode
    densify: bool
    png_compression: int
    track: PoseTrack | None = None  # for deskew
    T_body_lidar: NDArray[np.float64] | None = None
    pose_tolerance_ns: int = 0
    max_pose_gap_ns: int = 0


@dataclass
class SplitResult:
    folder: Path
    frames: int
    skipped: dict[str, int]
    extent_m: tuple[float, float]


# --- pass 1 ------------------------------------------------------------------------------------
def _first(bag: Bag, topic: str) -> Any:
    for _, _, msg in bag.read([topic]):
        return msg
    raise DatasetError(f"{bag.path}: topic {topic} has no messages")


def _stamps(bag: Bag, topics: Sequence[str]) -> dict[str, NDArray[np.int64]]:
    out: dict[str, list[int]] = {t: [] for t in topics}
    for conn, _, raw in bag.messages(topics):
        out[conn.topic].append(bag.stamp_ns(raw, conn.topic))
    return {t: np.asarray(v, dtype=np.int64) for t, v in out.items()}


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


def plan_bag(path: Path, opts: BuildOptions, calib: Calibration, camera_file: CameraModel | None,
             tum_track: PoseTrack | None) -> BagPlan:
    """Pass 1 over one bag: topics, stamps, intrinsics, pose track, association and poses."""
    with Bag(path) as bag:
        lidar = bag.resolve_topic(opts.lidar_topic, (POINTCLOUD2,), "lidar")
        image = bag.resolve_topic(opts.image_topic, IMAGE_TYPES, "image")
        info = None
        if camera_file is None and (opts.camera_info_topic or CAMERA_INFO in bag.topics.values()):
            info = bag.resolve_topic(opts.camera_info_topic, (CAMERA_INFO,), "camera_info")
        stamps = _stamps(bag, [lidar, image])
        scan_msg, image_msg = _first(bag, lidar), _first(bag, image)
        lidar_frame = str(scan_msg.header.frame_id).lstrip("/")
        image_frame = str(image_msg.header.frame_id).lstrip("/")
        image_type = bag.topics[image]
        if camera_file is not None:
            camera, camera_source = camera_file, "--camera-info file"
        elif info is not None:
            camera, camera_source = camera_from_info(_first(bag, info), f"{path}: {info}"), f"{info} topic"
        else:
            camera, camera_source = calib.camera, "calibration file"
        size = _image_size(image_msg, image_type, f"{path}: {image}")
        if size != camera.size:
            raise DatasetError(f"{path}: {image} images are {size[0]}x{size[1]} but the intrinsics from the "
                               f"{camera_source} are {camera.width}x{camera.height}")
        if tum_track is not None:
            track, world = tum_track, "world"
            body = (opts.pose_frame or lidar_frame).lstrip("/")
        else:
            if opts.pose_topic is None:
                raise DatasetError(f"{path}: no pose source: give --pose-topic or --poses FILE.tum")
            track = read_pose_track(bag, opts.pose_topic, opts.pose_parent, opts.pose_child)
            world, body = track.parent or "world", (track.child or opts.pose_frame or lidar_frame)
        static = read_static_transforms(bag)
    T_body_lidar, how = _body_to_lidar(body, lidar_frame, image_frame, calib, static, str(path))
    plan = BagPlan(path, lidar, image, image_type, info, stamps[lidar], stamps[image], lidar_frame, body, world,
                   T_body_lidar, how, track, camera=camera, camera_source=camera_source)
    if len(plan.scan_stamps_ns) < 2:
        raise DatasetError(f"{path}: {lidar} has {len(plan.scan_stamps_ns)} scans, need at least 2")
    tolerance = opts.sync_tolerance_ns
    if tolerance is None:
        tolerance = scan_period_ns(plan.scan_stamps_ns) // 2
    pairs = associate(plan.scan_stamps_ns, plan.image_stamps_ns, tolerance, opts.sample_on)
    plan.skipped.update(pairs.skipped)
    T_world_body, ok = track.interpolate(plan.image_stamps_ns[pairs.image_index], opts.pose_tolerance_ns,
                                         opts.max_pose_gap_ns)
    plan.skipped["no_pose_within_tolerance"] += int((~ok).sum())
    plan.scan_index, plan.image_index = pairs.scan_index[ok], pairs.image_index[ok]
    # the stored pose: camera optical frame in the world
    T_body_cam = T_body_lidar @ invert(calib.T_cam_lidar)
    plan.T_world_cam = T_world_body[ok] @ T_body_cam
    plan.skipped = Counter({k: v for k, v in plan.skipped.items() if v})
    return plan


# --- workers -----------------------------------------------------------------------------------
_CONTEXT: RenderContext | None = None


def _init_worker(context: RenderContext) -> None:
    global _CONTEXT
    _CONTEXT = context
    cv2.setNumThreads(1)


def _write_png(path: Path, image: NDArray[Any], level: int) -> None:
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, level])
    if not ok:
        raise DatasetError(f"{path}: PNG encoding failed")
    write_bytes_atomic(path, buf.tobytes())


def render_sample(name: str, image: tuple[str, Any], points_lidar: NDArray[Any],
                  point_times: NDArray[np.int64] | None, image_stamp_ns: int) -> str | None:
    """Write one sample's PNGs; returns a skip reason or None when written."""
    ctx = _CONTEXT
    assert ctx is not None, "worker not initialised"
    kind, payload = image
    if kind == "compressed":
        rgb = decode_compressed_bytes(payload[1], payload[0], f"sample {name}")
        if (rgb.shape[1], rgb.shape[0]) != ctx.camera.size:
            raise DatasetError(f"sample {name}: image is {rgb.shape[1]}x{rgb.shape[0]}, intrinsics are "
                               f"{ctx.camera.width}x{ctx.camera.height}")
        rgb = resize_rgb(rgb, ctx.size_wh)
    else:
        rgb = payload
    points = points_lidar
    if point_times is not None:
        assert ctx.track is not None and ctx.T_body_lidar is not None
        moved = deskew_points(points, point_times, image_stamp_ns, ctx.track, ctx.T_body_lidar,
                              ctx.pose_tolerance_ns, ctx.max_pose_gap_ns)
        if moved is None:
            return "no_pose_for_deskew"
        points = moved
    range_mm = range_channel_mm(points, ctx.T_cam_lidar, ctx.camera, ctx.size_wh, ctx.range_mode)
    _write_png(ctx.folder / "range" / name, range_mm, ctx.png_compression)
    if ctx.densify:
        _write_png(ctx.folder / "range_dense" / name, densify_mm(range_mm), ctx.png_compression)
    _write_png(ctx.folder / "rgb" / name, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), ctx.png_compression)
    return None


class _Runner:
    """Runs :func:`render_sample` inline (1 worker) or in processes with a bounded queue."""

    def __init__(self, context: RenderContext, workers: int) -> None:
        self.pool: cf.ProcessPoolExecutor | None = None
        self.inflight: deque[tuple[int, cf.Future[str | None]]] = deque()
        self.limit = 2 * workers
        if workers > 1:
            self.pool = cf.ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(context,))
        else:
            _init_worker(context)

    def submit(self, pos: int, *args: Any) -> list[tuple[int, str | None]]:
        if self.pool is None:
            return [(pos, render_sample(*args))]
        self.inflight.append((pos, self.pool.submit(render_sample, *args)))
        done = []
        while len(self.inflight) >= self.limit:
            done.append(self._pop())
        return done

    def _pop(self) -> tuple[int, str | None]:
        pos, future = self.inflight.popleft()
        return pos, future.result()

    def drain(self) -> list[tuple[int, str | None]]:
        done = [self._pop() for _ in range(len(self.inflight))]
        if self.pool is not None:
            self.pool.shutdown()
        return done

    def abort(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


# --- pass 2 ------------------------------------------------------------------------------------
def _time_field(names: Sequence[str]) -> str | None:
    return next((n for n in TIME_FIELDS if n in names), None)


def stream_bag(plan: BagPlan, opts: BuildOptions, context: RenderContext, done: set[str],
               progress: Any) -> tuple[set[int], Counter[str]]:
    """Pass 2 over one bag; returns the sample positions written and skips."""
    skipped: Counter[str] = Counter()
    written: set[int] = set()
    todo = [i for i, n in enumerate(plan.names) if n not in done]
    written.update(i for i, n in enumerate(plan.names) if n in done)
    progress.update(len(plan.names) - len(todo))
    scans: dict[int, list[int]] = {}
    images: dict[int, int] = {}
    for pos in todo:
        scans.setdefault(int(plan.scan_index[pos]), []).append(pos)
        images[int(plan.image_index[pos])] = pos
    pending: dict[int, dict[str, Any]] = {}
    counters = {plan.lidar_topic: 0, plan.image_topic: 0}
    runner = _Runner(context, opts.workers)
    source = f"{plan.path}: {plan.lidar_topic}"
    try:
        with Bag(plan.path) as bag:
            for conn, _, raw in bag.messages([plan.lidar_topic, plan.image_topic]):
                i = counters[conn.topic]
                counters[conn.topic] = i + 1
                if conn.topic == plan.lidar_topic:
                    if i not in scans:
                        continue
                    msg = bag.deserialize(raw, conn.msgtype, conn.topic)
                    tfield = _time_field([f.name for f in msg.fields]) if opts.deskew else None
                    if opts.deskew and tfield is None:
                        raise DatasetError(f"{source}: --deskew needs a per-point time field "
                                           f"({', '.join(TIME_FIELDS)}); fields: "
                                           f"{', '.join(f.name for f in msg.fields)}")
                    cloud = decode_pointcloud2(msg, [tfield] if tfield else [], source=source)
                    stamp = int(plan.scan_stamps_ns[i])
                    times = point_times_ns(cloud[tfield], stamp) if tfield else None
                    item: Any = ("scan", cloud["xyz"].astype(np.float32), times)
                    targets = scans.pop(i)
                else:
                    if i not in images:
                        continue
                    msg = bag.deserialize(raw, conn.msgtype, conn.topic)
                    if conn.msgtype == COMPRESSED_IMAGE:
                        data = np.asarray(msg.data, dtype=np.uint8).tobytes()
                        item = ("image", ("compressed", (str(msg.format), data)))
                    else:
                        rgb = decode_raw_image(msg, f"{plan.path}: {plan.image_topic}")
                        if (rgb.shape[1], rgb.shape[0]) != context.camera.size:
                            raise DatasetError(f"{plan.path}: {plan.image_topic} image {i} is "
                                               f"{rgb.shape[1]}x{rgb.shape[0]}, intrinsics are "
                                               f"{context.camera.width}x{context.camera.height}")
                        item = ("image", ("raw", resize_rgb(rgb, context.size_wh)))
                    targets = [images.pop(i)]
                for pos in targets:
                    entry = pending.setdefault(pos, {})
                    entry[item[0]] = item[1:]
                    if "scan" in entry and "image" in entry:
                        del pending[pos]
                        xyz, times = entry["scan"]
                        if len(xyz) == 0:
                            _finish(pos, "empty_scan", written, skipped, progress)
                            continue
                        for p, reason in runner.submit(pos, plan.names[pos], entry["image"][0], xyz, times,
                                                       int(plan.image_stamps_ns[plan.image_index[pos]])):
                            _finish(p, reason, written, skipped, progress)
                while len(pending) > PENDING_LIMIT:
                    oldest = min(pending)
                    del pending[oldest]
                    _finish(oldest, "partner_not_found_in_stream", written, skipped, progress)
        for p, reason in runner.drain():
            _finish(p, reason, written, skipped, progress)
    except BaseException:
        runner.abort()
        raise
    lost = len(todo) - (len(written) - (len(plan.names) - len(todo))) - sum(skipped.values())
    if lost:
        skipped["partner_not_found_in_stream"] += lost
        progress.update(lost)
    return written, skipped


def _finish(pos: int, reason: str | None, written: set[int], skipped: Counter[str], progress: Any) -> None:
    if reason is None:
        written.add(pos)
    else:
        skipped[reason] += 1
    progress.update(1)


# --- the split ---------------------------------------------------------------------------------
def _promote(tmp: Path, target: Path) -> None:
    if target.exists():
        old = target.with_name(f".{target.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(target, old)
        os.replace(tmp, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, target)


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
    plans: list[BagPlan] = []
    for path in bags:
        plans.append(plan_bag(Path(path), opts, calib, camera_file, tum_track))
    camera = plans[0].camera
    assert camera is not None
    for plan in plans[1:]:
        if plan.camera is None or plan.camera.size != camera.size or not np.allclose(plan.camera.K, camera.K):
            raise DatasetError(f"{plan.path}: intrinsics differ from {plans[0].path} (one split, one camera)")
    size_wh = opts.size_wh or camera.size
    _check_compatible(existing, calib, camera, size_wh, root, opts.split)
    count = 0
    for plan in plans:
        plan.names = [f"{count + k:06d}.png" for k in range(len(plan.scan_index))]
        count += len(plan.names)

    partial = root / f".{opts.split}.partial"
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
    done = _finished_names(partial, opts.densify)

    skipped: Counter[str] = Counter()
    keep_stamps: list[NDArray[np.int64]] = []
    keep_poses: list[NDArray[np.float64]] = []
    keep_names: list[str] = []
    with tqdm(total=count, unit="frame", desc=f"build {opts.split}", disable=not progress) as bar:
        for plan in plans:
            context = RenderContext(partial, camera, calib.T_cam_lidar, size_wh, opts.range_mode, opts.densify,
                                    opts.png_compression, plan.track if opts.deskew else None,
                                    plan.T_body_lidar if opts.deskew else None, opts.pose_tolerance_ns,
                                    opts.max_pose_gap_ns)
            written, bag_skips = stream_bag(plan, opts, context, done, bar)
            skipped.update(plan.skipped)
            skipped.update(bag_skips)
            plan.skipped.update(bag_skips)
            order = sorted(written)
            keep_names.extend(plan.names[i] for i in order)
            keep_stamps.append(plan.image_stamps_ns[plan.image_index[order]])
            keep_poses.append(plan.T_world_cam[order])
    stamps = np.concatenate(keep_stamps) if keep_stamps else np.zeros(0, np.int64)
    poses = np.concatenate(keep_poses) if keep_poses else np.zeros((0, 4, 4))
    if len(keep_names) == 0:
        raise DatasetError(f"split {opts.split!r}: no sample was written (skipped: {dict(skipped) or 'none'})")
    write_tum(partial / "poses.tum", stamps, poses,
              comment=f"fusionloc {opts.split}: camera optical frame in the world at image header stamps")
    (partial / "build.yaml").unlink()
    _promote(partial, final)
    write_manifest(root, opts.split, [rgb_relpath(opts.split, n) for n in keep_names], poses)
    span = extent_m(poses)
    _update_dataset_yaml(root, existing, opts, calib, calibration_source, camera, plans, size_wh,
                         len(keep_names), dict(skipped), span)
    return SplitResult(final, len(keep_names), dict(skipped), span)


def _finished_names(partial: Path, densify: bool) -> set[str]:
    names = {p.name for p in (partial / "rgb").glob("*.png")} & {p.name for p in (partial / "range").glob("*.png")}
    if densify:
        names &= {p.name for p in (partial / "range_dense").glob("*.png")}
    return names


def _update_dataset_yaml(root: Path, existing: dict[str, Any], opts: BuildOptions, calib: Calibration,
                         calibration_source: str, camera: CameraModel, plans: list[BagPlan],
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
                "resize": "cv2.resize, INTER_AREA when shrinking, INTER_LINEAR when enlarging"},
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
        "bags": [p.describe() for p in plans],
    }
    write_dataset_yaml(root, data)
