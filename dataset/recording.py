"""Load a calibration recording (a ROS1 bag, a rosbag2 folder with sqlite3 or mcap, or a KITTI folder)
into a :class:`fusionloc.calib.frames.Recording`.

Bags: topics by name or, when unambiguous, by type (PointCloud2, Image/CompressedImage,
CameraInfo); header stamps; the ``ring`` field when present. Intrinsics from the CameraInfo topic
or a ROS/OpenCV YAML. KITTI folders (``velodyne/*.bin``, ``image_2/*.png``, ``calib/``): scans in
scan order, intrinsics and the initial extrinsic from the raw data set's
``calib/calib_velo_to_cam.txt`` + ``calib_cam_to_cam.txt`` or else from the first frame's object
``calib/<frame>.txt`` (frames whose calib differs are refused). Every error is one line naming
the file or topic.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.formats import kitti_raw_pair, read_camera_yaml, read_kitti_object_calib, read_kitti_raw_calib
from fusionloc.calib.frames import CameraImage, LidarScan, Recording
from fusionloc.dataset.bagread import CAMERA_INFO, IMAGE_TYPES, POINTCLOUD2, Bag
from fusionloc.dataset.deskew import point_times_ns, time_field
from fusionloc.dataset.images import camera_from_info, decode_image
from fusionloc.dataset.pointcloud import decode_pointcloud2
from fusionloc.dataset.probe import first_message
from fusionloc.dataset.scan_motion import bag_motion, move_scans_to_images
from fusionloc.errors import BagError, DatasetError, FormatError, InputError

log = logging.getLogger(__name__)

KITTI_STEP_NS = 100_000_000  # KITTI frames carry no stamps: 10 Hz, each image with its scan
KITTI_RECORD_BYTES = 16  # velodyne/*.bin: float32 x, y, z, reflectance per point


@dataclass(frozen=True)
class InputOptions:
    """Topic names (None = detect), an intrinsics file, a cap on the frames read, for KITTI folders
    the range of frame numbers (inclusive) to read, and for bags whether to move each scan to its
    image's time with the bag's pose track (``pose_topic``, None = the only one; see
    :mod:`fusionloc.dataset.scan_motion`)."""

    lidar_topic: str | None = None
    image_topic: str | None = None
    camera_info_topic: str | None = None
    camera_info_file: Path | None = None
    max_frames: int | None = None
    kitti_frames: tuple[int, int] | None = None
    move_to_images: bool = False
    pose_topic: str | None = None


def is_kitti_folder(path: Path) -> bool:
    return path.is_dir() and (path / "velodyne").is_dir() and (path / "image_2").is_dir()


def load_recording(path: Path, options: InputOptions | None = None, *, progress: bool = True) -> Recording:
    """Read ``path`` (bag, rosbag2 folder or KITTI folder) into a :class:`Recording`."""
    opts = options or InputOptions()
    if not path.exists():
        raise InputError(f"{path}: input not found")
    if is_kitti_folder(path):
        return load_kitti(path, opts, progress=progress)
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        found = sorted({p.suffix for p in path.iterdir() if p.is_file() and p.suffix})
        raise InputError(f"{path}: not a recording folder (found {', '.join(found) or 'no'} files): expected a ROS1 "
                         ".bag file, a rosbag2 folder (with metadata.yaml), or a KITTI folder with subfolders "
                         "velodyne/ image_2/ calib/")
    return load_bag(path, opts, progress=progress)


def load_bag(path: Path, opts: InputOptions, *, progress: bool = True) -> Recording:
    scans: list[LidarScan] = []
    images: list[CameraImage] = []
    with Bag(path) as bag:
        lidar = bag.resolve_topic(opts.lidar_topic, (POINTCLOUD2,), "lidar")
        image = bag.resolve_topic(opts.image_topic, IMAGE_TYPES, "image")
        camera: CameraModel | None = read_camera_yaml(opts.camera_info_file) if opts.camera_info_file else None
        info = None
        if camera is None:
            try:
                info = bag.resolve_topic(opts.camera_info_topic, (CAMERA_INFO,), "camera-info")
            except BagError as err:
                raise InputError(f"{bag.path}: missing intrinsics: no usable CameraInfo topic ({err}); "
                                 "give --camera-info FILE") from err
        topics = [lidar, image] + ([info] if info else [])
        total = sum(bag.message_count(t) for t in topics)
        fields: tuple[str, ...] | None = None
        times_field: str | None = None
        point_times: list[NDArray[np.int64] | None] = []
        for conn, _, raw in tqdm(bag.messages(topics), total=total, desc="reading bag", unit="msg",
                                 disable=not progress):
            if conn.topic == info:
                if camera is None:
                    camera = camera_from_info(bag.deserialize(raw, conn.msgtype, conn.topic), f"{bag.path}: {info}")
                continue
            if opts.max_frames and conn.topic == lidar and len(scans) >= opts.max_frames:
                continue
            if opts.max_frames and conn.topic == image and len(images) >= opts.max_frames:
                continue
            stamp = bag.stamp_ns(raw, conn.topic)
            msg = bag.deserialize(raw, conn.msgtype, conn.topic)
            if conn.topic == lidar:
                if fields is None:
                    fields, times_field = _cloud_fields(msg, opts.move_to_images)
                cloud = decode_pointcloud2(msg, fields, source=f"{bag.path}: {lidar}")
                scans.append(LidarScan.build(stamp, cloud["xyz"], cloud.get("ring"), intensity=cloud.get("intensity"),
                                             source=f"{bag.path}: {lidar} scan at {stamp} ns"))
                point_times.append(None if times_field is None else point_times_ns(cloud[times_field], stamp))
            else:
                images.append(CameraImage(stamp, decode_image(msg, f"{bag.path}: {image}")))
        if not scans:
            raise BagError(f"{bag.path}: lidar topic {lidar} has no messages")
        if not images:
            raise BagError(f"{bag.path}: image topic {image} has no messages")
        if camera is None:
            raise InputError(f"{bag.path}: missing intrinsics: camera-info topic {info} has no messages; "
                             "give --camera-info FILE")
        notes = {"motion": "not moved: the scans as recorded"}
        if opts.move_to_images:
            scans, notes["motion"] = _moved_scans(bag, lidar, scans, point_times, images, opts.pose_topic)
    order = np.argsort([s.stamp_ns for s in scans], kind="stable")
    images.sort(key=lambda i: i.stamp_ns)
    return Recording([scans[i] for i in order], images, camera, None, str(path), notes)


def _cloud_fields(msg: Any, with_times: bool) -> tuple[tuple[str, ...], str | None]:
    """The optional fields to decode (``ring`` and ``intensity`` when present, and the time field)
    and, for moving scans, the cloud's per-point time field."""
    names = [f.name for f in msg.fields]
    times = time_field(names) if with_times else None
    wanted = (n if n in names else None for n in ("ring", "intensity"))
    return tuple(n for n in (*wanted, times) if n is not None), times


def _moved_scans(bag: Bag, lidar: str, scans: list[LidarScan], point_times: list[NDArray[np.int64] | None],
                 images: list[CameraImage], pose_topic: str | None) -> tuple[list[LidarScan], str]:
    """The scans moved to their images' times, and what was done (for the calibration file)."""
    lidar_frame = str(first_message(bag, lidar).header.frame_id).lstrip("/")
    motion, how = bag_motion(bag, lidar_frame, pose_topic)
    if motion is None:
        log.warning("%s: scans not moved to their images' times: %s; on a moving rig each scan and its image "
                    "disagree by the motion between their stamps", bag.path, how)
        return scans, f"not moved: {how}"
    moved, count = move_scans_to_images(scans, point_times, images, motion)
    per_point = "per-point times" if all(t is not None for t in point_times) else "scan stamps (no time field)"
    log.info("%s: %d of %d scans moved to their images' times (%s, %s)", bag.path, count, len(scans), how, per_point)
    return moved, f"{count} of {len(scans)} scans moved to their images' times: {how}, {per_point}"


def load_kitti(path: Path, opts: InputOptions, *, progress: bool = True) -> Recording:
    bins = sorted((path / "velodyne").glob("*.bin"))
    if opts.kitti_frames is not None:
        first, last = opts.kitti_frames
        bins = [b for b in bins if b.stem.isdigit() and first <= int(b.stem) <= last]
    if opts.max_frames:
        bins = bins[: opts.max_frames]
    if not bins:
        raise DatasetError(f"{path / 'velodyne'}: no .bin scans")
    scans, images = [], []
    camera: CameraModel | None = read_camera_yaml(opts.camera_info_file) if opts.camera_info_file else None
    T_init = None
    raw_pair = kitti_raw_pair(path / "calib") if (path / "calib").is_dir() else None
    if raw_pair is not None:
        raw_camera, T_init = read_kitti_raw_calib(*raw_pair)
        camera = camera or raw_camera
    for k, scan_path in enumerate(tqdm(bins, desc="reading KITTI", unit="frame", disable=not progress)):
        stem = scan_path.stem
        image_path = path / "image_2" / f"{stem}.png"
        bgr = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DatasetError(f"{image_path}: missing or unreadable image for scan {scan_path.name}")
        size = scan_path.stat().st_size
        if size == 0 or size % KITTI_RECORD_BYTES:
            raise FormatError(f"{scan_path}: {size} bytes is not a whole number of x y z reflectance records "
                              f"({KITTI_RECORD_BYTES} bytes each: 4 float32)")
        records = np.fromfile(scan_path, dtype=np.float32).reshape(-1, 4)
        xyz = records[:, :3].astype(np.float64)
        calib_path = path / "calib" / f"{stem}.txt"
        if calib_path.is_file():
            cam_k, T_k = read_kitti_object_calib(calib_path, bgr.shape[1], bgr.shape[0])
            if T_init is None:
                T_init = T_k
                camera = camera or cam_k
            elif np.abs(T_k - T_init).max() > 1e-9 or (camera is not None and np.abs(cam_k.K - camera.K).max() > 1e-9):
                raise DatasetError(f"{calib_path}: calibration differs from the first frame's; "
                                   "calibrate frames of one recording day together")
        stamp = k * KITTI_STEP_NS
        scans.append(LidarScan.build(stamp, xyz, intensity=records[:, 3], scan_ordered=True, source=str(scan_path)))
        images.append(CameraImage(stamp, np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)))
    if camera is None:
        raise InputError(f"{path}: missing intrinsics: no calib/*.txt (object or raw) and no --camera-info FILE")
    notes = {"motion": "not moved (KITTI frames: each image is taken as the LiDAR sweeps past the camera)"}
    return Recording(scans, images, camera, T_init, str(path), notes)
