"""A synthetic drive bag with exact ground truth, for the dataset benchmark and round-trip tests.

The rig (base_link, LiDAR, camera) drives a circle inside a box-shaped room whose walls and floor
are sampled as world points. Every scan holds the room's points in the LiDAR frame at each point's
own time (a rotating sweep: per-point ``time`` offsets over one scan period), so ``--deskew`` has
something to undo; with ``sweep_s=0`` all points share the scan stamp. Odometry (world ->
base_link) at 50 Hz, ``/tf_static`` base_link -> LiDAR, CameraInfo, images at ``camera_hz``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.camera import CameraModel, pinhole
from fusionloc.calib.transforms import R_BODY_OPTICAL, compose, from_rotvec, invert
from fusionloc.dataset.bagwrite import BagWriter
from fusionloc.dataset.rosmsg import BagFormat

T0_NS = 1_700_000_000_000_000_000
SCAN_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"),
                       ("time", "<f4")])
# camera optical (x right, y down, z forward) from LiDAR (x forward, y left, z up)


@dataclass(frozen=True)
class DriveTruth:
    """Ground truth of a synthetic drive."""

    camera: CameraModel
    T_cam_lidar: NDArray[np.float64]
    T_base_lidar: NDArray[np.float64]
    points_world: NDArray[np.float64]
    scan_stamps_ns: NDArray[np.int64]
    image_stamps_ns: NDArray[np.int64]
    radius_m: float
    speed_rad_s: float

    def T_world_base(self, stamps_ns: NDArray[np.int64]) -> NDArray[np.float64]:
        """Exact base pose (N,4,4) on the circle at ``stamps_ns``."""
        t = (np.asarray(stamps_ns, dtype=np.int64) - T0_NS) * 1e-9
        a = self.speed_rad_s * t
        T = np.tile(np.eye(4), (len(t), 1, 1))
        c, s = np.cos(a + np.pi / 2), np.sin(a + np.pi / 2)  # heading along the tangent
        T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
        T[:, 0, 3], T[:, 1, 3] = self.radius_m * np.cos(a), self.radius_m * np.sin(a)
        return T

    def T_world_cam(self, stamps_ns: NDArray[np.int64]) -> NDArray[np.float64]:
        return self.T_world_base(stamps_ns) @ self.T_base_lidar @ invert(self.T_cam_lidar)


def room_points(n: int, rng: np.random.Generator, half_m: float = 12.0, height_m: float = 4.0) -> NDArray[np.float64]:
    """``n`` points (n,3) on the four walls and the floor of a square room centred at the origin."""
    face = rng.integers(0, 5, n)
    u, v = rng.uniform(-half_m, half_m, n), rng.uniform(-0.5, height_m, n)
    pts = np.empty((n, 3))
    walls = [(half_m, None), (-half_m, None), (None, half_m), (None, -half_m)]
    for k, (x, y) in enumerate(walls):
        m = face == k
        pts[m, 0] = x if x is not None else u[m]
        pts[m, 1] = y if y is not None else u[m]
        pts[m, 2] = v[m]
    m = face == 4
    pts[m, 0], pts[m, 1], pts[m, 2] = u[m], rng.uniform(-half_m, half_m, int(m.sum())), -0.5
    return pts


def _base_image(size: tuple[int, int], rng: np.random.Generator) -> NDArray[np.uint8]:
    w, h = size
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([(xx * 255 // max(w - 1, 1)), (yy * 255 // max(h - 1, 1)), ((xx + yy) // 8) % 256], axis=2)
    noise = rng.integers(0, 8, (h, w, 3))
    return (img + noise).clip(0, 255).astype(np.uint8)


def write_drive_bag(path: str | os.PathLike[str], fmt: BagFormat = "ros1", *, scans: int = 10,
                    size: tuple[int, int] = (160, 120), camera_hz: float = 30.0, points: int = 4000,
                    sweep_s: float = 0.1, compressed: bool = False, image_offset_ns: int = 3_000_000,
                    rng: int | np.random.Generator | None = 0) -> DriveTruth:
    """Write the drive bag at ``path``; returns its ground truth."""
    gen = np.random.default_rng(rng)
    w, h = size
    camera = pinhole(w, h, 0.8 * w, 0.8 * w, (w - 1) / 2 + 1.5, (h - 1) / 2 - 1.0, (-0.05, 0.01, 0.001, -0.001, 0.0))
    T_align = np.eye(4)
    T_align[:3, :3] = R_BODY_OPTICAL.T  # optical axes from the LiDAR's
    T_cam_lidar = compose(from_rotvec([0.02, -0.01, 0.015], [0.05, -0.08, -0.12]), T_align)
    T_base_lidar = from_rotvec([0.0, 0.0, 0.03], [0.3, 0.0, 1.2])
    truth = DriveTruth(camera, T_cam_lidar, T_base_lidar, room_points(points, gen),
                       T0_NS + np.arange(scans, dtype=np.int64) * 100_000_000,
                       np.zeros(0, np.int64), radius_m=4.0, speed_rad_s=0.3)
    period = 1e9 / camera_hz
    n_images = int((scans * 100_000_000) / period)
    image_stamps = T0_NS + image_offset_ns + np.rint(np.arange(n_images) * period).astype(np.int64)
    truth = replace(truth, image_stamps_ns=image_stamps)
    odom_stamps = T0_NS - 200_000_000 + np.arange(int((scans * 0.1 + 0.4) * 50)) * 20_000_000
    base = _base_image(size, gen)
    events: list[tuple[int, int, str, int]] = [(int(s), 1, "scan", k) for k, s in enumerate(truth.scan_stamps_ns)]
    events += [(int(s), 2, "image", k) for k, s in enumerate(image_stamps)]
    events += [(int(s), 0, "odom", k) for k, s in enumerate(odom_stamps)]
    events.sort()
    odom_T = truth.T_world_base(odom_stamps)
    with BagWriter(path, fmt) as bag:
        bag.add_tf_static(int(odom_stamps[0]), [("base_link", "velodyne", T_base_lidar),
                                                ("velodyne", "camera_optical", T_cam_lidar)])
        bag.add_camera_info("/camera/camera_info", int(image_stamps[0]), "camera_optical", camera)
        for stamp, _, kind, k in events:
            if kind == "odom":
                bag.add_odometry("/odom", stamp, "world", "base_link", odom_T[k])
            elif kind == "image":
                img = np.roll(base, 3 * k, axis=1)
                if compressed:
                    bag.add_compressed_image("/camera/image_raw/compressed", stamp, "camera_optical", img, "jpeg")
                else:
                    bag.add_image("/camera/image_raw", stamp, "camera_optical", img, "rgb8")
            else:
                bag.add_pointcloud2("/velodyne_points", stamp, "velodyne", scan_points(truth, k, sweep_s, gen))
    return truth


def scan_points(truth: DriveTruth, k: int, sweep_s: float, rng: np.random.Generator) -> NDArray[np.void]:
    """Scan ``k``: every room point in the LiDAR frame at its own time within the sweep."""
    world = truth.points_world
    offsets = np.sort(rng.uniform(0.0, sweep_s, len(world))) if sweep_s > 0 else np.zeros(len(world))
    stamps = truth.scan_stamps_ns[k] + np.rint(offsets * 1e9).astype(np.int64)
    # bin times to 0.1 ms, as a spinning LiDAR fires in groups
    stamps = stamps // 100_000 * 100_000 + 50_000 if sweep_s > 0 else stamps
    T_lidar_world = np.linalg.inv(truth.T_world_base(stamps) @ truth.T_base_lidar)
    local = np.einsum("nij,nj->ni", T_lidar_world[:, :3, :3], world) + T_lidar_world[:, :3, 3]
    out = np.zeros(len(world), SCAN_DTYPE)
    out["x"], out["y"], out["z"] = local.T
    out["intensity"] = 10.0
    out["time"] = ((stamps - truth.scan_stamps_ns[k]) * 1e-9).astype(np.float32)
    return out


def write_calibration_yaml(path: str | os.PathLike[str], truth: DriveTruth) -> Path:
    """The drive's true calibration as the project's YAML."""
    from fusionloc.calib.formats import Calibration, write_calibration

    write_calibration(path, Calibration(truth.T_cam_lidar, truth.camera, lidar_frame="velodyne",
                                        camera_frame="camera_optical"))
    return Path(path)
