"""The first look at a bag before a build: topics, frames, intrinsics, image size, ``/tf_static`` and
the pose source, gathered in a :class:`BagReport` that later records what the bag contributed.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.formats import Calibration
from fusionloc.dataset.bagread import (
    CAMERA_INFO,
    COMPRESSED_IMAGE,
    IMAGE_TYPES,
    ODOMETRY,
    POINTCLOUD2,
    POSE_COV_STAMPED,
    POSE_STAMPED,
    TF_MESSAGE,
    TRANSFORM_STAMPED,
    Bag,
)
from fusionloc.dataset.images import camera_from_info, decode_compressed_image
from fusionloc.dataset.options import BuildOptions
from fusionloc.dataset.poses import GrowingTrack, PoseSource, PoseTrack, StaticTransforms, read_static_transforms
from fusionloc.errors import BagError, DatasetError

log = logging.getLogger("fusionloc.dataset.build")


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
    pose_topic: str | None  # None: poses from a TUM file
    damage: str | None  # what was lost of a damaged bag (None: the bag is intact)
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
            "camera_source": self.camera_source, "pose_topic": self.pose_topic, "damage": self.damage,
            "time_range_ns": [self.first_ns, self.last_ns] if self.first_ns is not None else [],
            "scans": self.scans, "images": self.images,
            "lidar_frame": self.lidar_frame, "body_frame": self.body_frame, "world_frame": self.world_frame,
            "T_body_lidar": np.round(self.T_body_lidar, 12).tolist(), "T_body_lidar_source": self.T_body_lidar_source,
            "sync_tolerance_s": None if self.sync_tolerance_ns is None else self.sync_tolerance_ns * 1e-9,
            "stamps_out_of_order": dict(self.out_of_order),
            "frames": self.frames, "skipped": dict(self.skipped),
        }


def first_message(bag: Bag, topic: str) -> Any:
    for conn, _, raw in bag.messages([topic]):
        return bag.deserialize(raw, conn.msgtype, topic)
    raise DatasetError(f"{bag.path}: topic {topic} has no messages")


def image_size(msg: Any, msgtype: str, source: str) -> tuple[int, int]:
    if msgtype == COMPRESSED_IMAGE:
        h, w = decode_compressed_image(msg, source).shape[:2]
        return w, h
    return int(msg.width), int(msg.height)


def body_to_lidar(body: str, lidar: str, image_frame: str, calib: Calibration, static: StaticTransforms,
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


def describe_camera(camera: CameraModel) -> str:
    """``WxH model fx fy cx cy`` of ``camera``, for messages."""
    fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
    return f"{camera.width}x{camera.height} {camera.model} fx {fx:.6g} fy {fy:.6g} cx {cx:.6g} cy {cy:.6g}"


def same_intrinsics(a: CameraModel, b: CameraModel) -> bool:
    return (a.size == b.size and a.model == b.model and np.allclose(a.K, b.K, rtol=1e-9, atol=1e-9)
            and a.distortion.shape == b.distortion.shape and np.allclose(a.distortion, b.distortion, atol=1e-12))


def recording_camera(bag: Bag, camera_info_topic: str | None, calib: Calibration, camera_file: CameraModel | None
                     ) -> tuple[CameraModel, str, str | None]:
    """The intrinsics of a recording and their source, by precedence: a ``--camera-info`` file, else
    the CameraInfo topic, else the calibration's camera; a warning names both when the one chosen
    differs from the calibration's. Returns (camera, source description, topic or None)."""
    if camera_file is not None:
        camera, source, info = camera_file, "--camera-info file", None
    elif camera_info_topic or CAMERA_INFO in bag.topics.values():
        info = bag.resolve_topic(camera_info_topic, (CAMERA_INFO,), "camera_info")
        camera, source = camera_from_info(first_message(bag, info), f"{bag.path}: {info}"), f"{info} topic"
    else:
        return calib.camera, "calibration file", None
    if not same_intrinsics(camera, calib.camera):
        log.warning("%s: the intrinsics of the %s (%s) differ from the calibration's (%s); the %s's are used "
                    "(precedence: --camera-info FILE, then the CameraInfo topic, then the calibration)",
                    bag.path, source, describe_camera(camera), describe_camera(calib.camera), source)
    return camera, source, info


POSE_MESSAGE_TYPES = (ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED, TRANSFORM_STAMPED)


def pose_topic(bag: Bag, opts: BuildOptions) -> str:
    """The pose topic: ``--pose-topic``, else the bag's only Odometry / PoseStamped /
    PoseWithCovarianceStamped / TransformStamped topic (tf topics need their frames named)."""
    if opts.pose_topic is not None:
        return opts.pose_topic
    try:
        return bag.resolve_topic(None, POSE_MESSAGE_TYPES, "pose")
    except BagError as err:
        tf = sorted(t for t, m in bag.topics.items() if m == TF_MESSAGE and t != "/tf_static")
        also = f"; or a tf topic ({', '.join(tf)}) with --pose-parent/--pose-child" if tf else ""
        raise DatasetError(f"{err}: give --pose-topic TOPIC or --poses FILE.tum{also}") from err


def open_stream(bag: Bag, opts: BuildOptions, calib: Calibration, camera_file: CameraModel | None,
                 tum_track: PoseTrack | None) -> tuple[BagReport, CameraModel, PoseTrack | GrowingTrack,
                                                      PoseSource | None]:
    """The first look at a bag: topics, frames, intrinsics, image size, /tf_static and the pose source."""
    path = bag.path
    lidar = bag.resolve_topic(opts.lidar_topic, (POINTCLOUD2,), "lidar")
    image = bag.resolve_topic(opts.image_topic, IMAGE_TYPES, "image")
    camera, camera_source, info = recording_camera(bag, opts.camera_info_topic, calib, camera_file)
    scan_msg, image_msg = first_message(bag, lidar), first_message(bag, image)
    lidar_frame = str(scan_msg.header.frame_id).lstrip("/")
    image_frame = str(image_msg.header.frame_id).lstrip("/")
    image_type = bag.topics[image]
    size = image_size(image_msg, image_type, f"{path}: {image}")
    if size != camera.size:
        raise DatasetError(f"{path}: {image} images are {size[0]}x{size[1]} but the intrinsics from the "
                           f"{camera_source} are {camera.width}x{camera.height}")
    source: PoseSource | None = None
    track: PoseTrack | GrowingTrack
    if tum_track is not None:
        track, world, body = tum_track, "world", (opts.pose_frame or lidar_frame).lstrip("/")
    else:
        source = PoseSource(bag, pose_topic(bag, opts), opts.pose_parent, opts.pose_child)
        if not any(source.poses(raw) for _, _, raw in bag.messages([source.topic])):
            raise source.nothing_found()
        world, body = source.parent or "world", source.child or (opts.pose_frame or lidar_frame).lstrip("/")
        track = GrowingTrack(world, body)
    static = read_static_transforms(bag)
    T_body_lidar, how = body_to_lidar(body, lidar_frame, image_frame, calib, static, str(path))
    salvage = bag.salvage
    report = BagReport(path, lidar, image, image_type, info, lidar_frame, body, world, T_body_lidar, how,
                       camera_source, source.topic if source else None,
                       salvage.describe() if salvage else None)
    return report, camera, track, source
