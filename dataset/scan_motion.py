"""Scans of a moving calibration recording, moved to the times of their images.

A scan is swept over ~0.1 s and stamped at one instant, its image taken at another; on a rig moving
at v m/s the two disagree by up to v times the gap (0.4 m at 4 m/s over 0.1 s), far more than the
centimetres a calibration resolves. With the bag's pose track (``T_world_body``) and ``/tf_static``
(``T_body_lidar``) every point is moved to the LiDAR frame at the stamp of the image nearest its scan
(:func:`fusionloc.dataset.deskew.deskew_points`): each point from its own time when the cloud has a
time field, else the whole scan from its stamp. The extrinsic being calibrated is not needed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.frames import CameraImage, LidarScan
from fusionloc.dataset.bagread import Bag
from fusionloc.dataset.deskew import apply_motions, point_motions
from fusionloc.dataset.poses import PoseTrack, read_pose_track, read_static_transforms
from fusionloc.dataset.probe import POSE_MESSAGE_TYPES
from fusionloc.errors import InputError

POSE_TOLERANCE_NS = 100_000_000  # a pose within 0.1 s of every time looked up (odometry runs at >= 10 Hz)


@dataclass(frozen=True)
class PoseMotion:
    """The rig's motion in a bag: the pose track of frame ``body`` (topic ``topic``) and ``T_body_lidar``."""

    track: PoseTrack
    T_body_lidar: NDArray[np.float64]
    topic: str
    body: str


def bag_motion(bag: Bag, lidar_frame: str, pose_topic: str | None) -> tuple[PoseMotion | None, str]:
    """The motion of the rig from ``pose_topic`` (default: the bag's only pose topic), or None with
    the reason none can be used."""
    topic = pose_topic
    if topic is None:
        found = sorted(t for t, m in bag.topics.items() if m in POSE_MESSAGE_TYPES)
        if len(found) != 1:
            return None, ("no pose topic in the bag" if not found else
                          f"{len(found)} pose topics ({', '.join(found)}): give --pose-topic")
        topic = found[0]
    elif topic not in bag.topics:
        raise InputError(f"{bag.path}: --pose-topic {topic}: no such topic (topics: {', '.join(sorted(bag.topics))})")
    track = read_pose_track(bag, topic)
    body = track.child.lstrip("/") or lidar_frame
    if body == lidar_frame:
        return PoseMotion(track, np.eye(4), topic, body), f"pose track {topic} of the LiDAR frame"
    static = read_static_transforms(bag)
    T_body_lidar = static.lookup(body, lidar_frame)
    if T_body_lidar is None:
        return None, (f"no /tf_static path from the pose frame {body!r} of {topic} to the LiDAR frame "
                      f"{lidar_frame!r}")
    return PoseMotion(track, T_body_lidar, topic, body), f"pose track {topic} of {body!r}, /tf_static to the LiDAR"


def move_scans_to_images(scans: list[LidarScan], point_times_ns: list[NDArray[np.int64] | None],
                         images: list[CameraImage], motion: PoseMotion) -> tuple[list[LidarScan], int]:
    """Each scan moved to the LiDAR frame at the stamp of its nearest image (the scan's stamp becomes
    that image's), with each point's sensor origin at its own time (``origins_lidar``); a scan whose
    poses are missing is kept as it was. Returns (scans, how many moved)."""
    image_ns = np.array([img.stamp_ns for img in images], dtype=np.int64)
    out, moved = [], 0
    for scan, times in zip(scans, point_times_ns, strict=True):
        target = int(image_ns[np.argmin(np.abs(image_ns - scan.stamp_ns))])
        t = np.full(len(scan.points_lidar), scan.stamp_ns, dtype=np.int64) if times is None else times
        motions = point_motions(t, target, motion.track, motion.T_body_lidar, POSE_TOLERANCE_NS)
        if motions is None:
            out.append(scan)
            continue
        # each point's sensor origin goes with it: its edge is found along the ray it was measured on
        out.append(LidarScan(target, apply_motions(scan.points_lidar, motions), scan.rings,
                             motions[:, :3, 3].astype(np.float32), scan.intensity))
        moved += 1
    return out, moved
