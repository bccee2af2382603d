"""``projection-vs-open3d``: project + z-buffer a VLP-16-like scan into a 1280x720 range image.

The reference is Open3D's ``project_to_depth_image`` at its faster thread setting: its parallel
z-buffer runs about 2.5x slower on this machine's 2 threads than on one, so both are timed and
the better one is compared."""

from __future__ import annotations

import numpy as np

from fusionloc.bench.common import BenchRow, check, median_seconds
from fusionloc.calib.camera import pinhole
from fusionloc.calib.projection import lidar_range_image
from fusionloc.calib.transforms import from_rotvec

T_CAM_LIDAR = from_rotvec([-np.pi / 2, 0.0, 0.0], [0.0, -0.1, 0.2]) @ from_rotvec([0.0, 0.0, -np.pi / 2])


def vlp16_like_scan(rng: np.random.Generator) -> np.ndarray:
    """16 rings x 1800 azimuths (28,800 points) around a rig in a street-like scene, LiDAR frame."""
    elevation = np.radians(np.linspace(-15.0, 15.0, 16))
    azimuth = np.radians(np.arange(1800) * 0.2)
    el, az = np.meshgrid(elevation, azimuth, indexing="ij")
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)
    # ground at z = -1.8 m, walls 8 m to each side, open 60 m ahead
    with np.errstate(divide="ignore"):
        t_ground = np.where(dirs[:, 2] < 0, -1.8 / dirs[:, 2], np.inf)
        t_wall = np.where(np.abs(dirs[:, 1]) > 1e-6, 8.0 / np.abs(dirs[:, 1]), np.inf)
    r = np.minimum(np.minimum(t_ground, t_wall), 60.0) + rng.normal(0, 0.02, len(dirs))
    return dirs * r[:, None]


def rows(quick: bool) -> list[BenchRow]:
    import open3d as o3d

    rng = np.random.default_rng(0)
    points_lidar = vlp16_like_scan(rng)
    camera = pinhole(1280, 720, 700.0, 700.0, 640.0, 360.0)
    repeats = 15 if quick else 51

    def ours() -> np.ndarray:
        return lidar_range_image(points_lidar, T_CAM_LIDAR, camera, mode="z")

    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor.from_numpy(points_lidar.astype(np.float32)))
    K = o3d.core.Tensor.from_numpy(np.ascontiguousarray(camera.K))
    E = o3d.core.Tensor.from_numpy(np.ascontiguousarray(T_CAM_LIDAR))

    def reference() -> np.ndarray:
        depth = cloud.project_to_depth_image(1280, 720, K, E, depth_scale=1.0, depth_max=100.0)
        return np.asarray(depth.as_tensor().numpy())[..., 0]

    # Outputs agree where both are defined (Open3D keeps float32 points, so compare to 1e-4 m)
    a, b = ours(), reference()
    both = (a > 0) & (b > 0)
    agree = bool(both.sum() > 0.95 * (b > 0).sum() and np.abs(a[both] - b[both]).max() < 1e-4)
    t_ours = median_seconds(ours, repeats)
    default_threads = o3d.utility.get_max_threads()
    t_ref = median_seconds(reference, repeats)
    try:
        o3d.utility.set_max_threads(1)
        t_ref = min(t_ref, median_seconds(reference, repeats))
    finally:
        o3d.utility.set_max_threads(default_threads)
    ratio = t_ref / t_ours
    return [BenchRow("projection-vs-open3d", t_ours * 1e3, t_ref * 1e3, "ms", ratio, ">= 1.5",
                     bool(check(ratio, ">=", 1.5)) and agree)]
