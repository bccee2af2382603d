"""Velodyne VLP-16 model of the rig simulator.

API: ``scan_lidar(world, T_map_lidar, rng, *, t_s=0.0, spec=VLP16) -> structured array`` with fields
``x y z intensity`` (float32, LiDAR frame, metres), ``ring`` (uint16, 0 = lowest beam) and ``time``
(float32, seconds after the scan stamp). ``T_map_lidar`` is either one pose (4,4) for a static rig
or a function ``times_s (K,) -> (K,4,4)`` giving the pose at each firing time after the scan start,
so points move with the rig during the sweep (each point is expressed in the LiDAR frame at its own
firing time, as a real sensor reports it). ``LidarSpec`` holds the sensor constants: 16 beams from
-15 to +15 deg, 0.2 deg azimuth steps at 10 Hz (clockwise seen from above), 100 m maximum range,
2 cm range noise, dropouts on grazing and dark surfaces, intensity from the material reflectivity
(0..100 diffuse, up to 255 retro-reflective as on a VLP-16).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.transforms import check_shape
from fusionloc.errors import SimulationError
from fusionloc.rng import RngLike, as_generator
from fusionloc.sim.kernels import lidar_hits
from fusionloc.sim.scene import PAINT_REFLECTIVITY
from fusionloc.sim.world import World

POINT_DTYPE = np.dtype([("x", np.float32), ("y", np.float32), ("z", np.float32), ("intensity", np.float32),
                        ("ring", np.uint16), ("time", np.float32)])
PoseSource = NDArray[np.float64] | Callable[[NDArray[np.float64]], NDArray[np.float64]]


@dataclass(frozen=True)
class LidarSpec:
    """Sensor constants (defaults: Velodyne VLP-16)."""

    elevations_deg: tuple[float, ...] = tuple(float(e) for e in range(-15, 16, 2))
    azimuth_step_deg: float = 0.2
    rate_hz: float = 10.0
    min_range_m: float = 0.5
    max_range_m: float = 100.0
    range_sigma_m: float = 0.02
    grazing_cos: float = 0.1          # no return below this cosine of incidence
    dark_reflectivity: float = 0.1    # returns thin out linearly below this reflectivity
    random_dropout: float = 0.002
    laser_spacing_s: float = 2.304e-6  # VLP-16 firing interval between consecutive lasers

    @property
    def columns(self) -> int:
        return int(round(360.0 / self.azimuth_step_deg))

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


VLP16 = LidarSpec()


@functools.lru_cache(maxsize=4)
def beam_directions(spec: LidarSpec = VLP16) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Unit beam directions (C,B,3) in the LiDAR frame and firing times (C,B) in seconds after the start
    (cached, read-only)."""
    el = np.radians(np.asarray(spec.elevations_deg))
    col = np.arange(spec.columns)
    az = -np.radians(spec.azimuth_step_deg) * col  # clockwise from +x seen from above
    ce = np.cos(el)
    d = np.stack([np.cos(az)[:, None] * ce, np.sin(az)[:, None] * ce, np.broadcast_to(np.sin(el), (len(az), len(el)))],
                 axis=2)
    times = col[:, None] * (spec.period_s / spec.columns) + np.arange(len(el))[None, :] * spec.laser_spacing_s
    d.setflags(write=False)
    times.setflags(write=False)
    return d, times


def scan_lidar(world: World, T_map_lidar: PoseSource, rng: RngLike = None, *, t_s: float = 0.0,
               spec: LidarSpec = VLP16) -> NDArray[np.void]:
    """One full revolution starting at ``t_s`` (seconds, selects the dynamic scene) -> points (N,) POINT_DTYPE."""
    gen = as_generator(rng)
    d_lidar, times = beam_directions(spec)
    C, B = times.shape
    rays_cb = np.empty((C, B, 6), dtype=np.float32)   # (column, beam) rays [origin, direction]
    if callable(T_map_lidar):
        poses = np.asarray(T_map_lidar(times[:, 0]), dtype=np.float64)
        if poses.shape != (C, 4, 4) or not np.all(np.isfinite(poses)):
            raise SimulationError(f"T_map_lidar(times): expected finite poses ({C},4,4), got {poses.shape}")
        rays_cb[:, :, :3] = poses[:, None, :3, 3]
        rays_cb[:, :, 3:] = np.matmul(d_lidar, poses[:, :3, :3].transpose(0, 2, 1))
    else:
        T = check_shape(T_map_lidar, (4, 4), "T_map_lidar")
        rays_cb[:, :, :3] = T[:3, 3]
        rays_cb[:, :, 3:] = d_lidar @ T[:3, :3].T
    rays = rays_cb.reshape(-1, 6)
    scene = world.scene_at(t_s)
    hits = scene.cast(rays)
    idx, rng_m, cos_inc, refl = lidar_hits(rays, hits.t, hits.tri, hits.normal, scene.reflectivity, scene.texture,
                                           PAINT_REFLECTIVITY, spec.min_range_m, spec.max_range_m)
    # dropouts: grazing incidence, dark (low reflectivity) surfaces, and a small random rate
    p_return = np.clip(refl / spec.dark_reflectivity, 0.0, 1.0) * (1.0 - spec.random_dropout)
    keep = (cos_inc >= spec.grazing_cos) & (gen.random(len(idx)) < p_return)
    idx, cos_inc, refl = idx[keep], cos_inc[keep], refl[keep]
    noisy = rng_m[keep] + gen.normal(0.0, spec.range_sigma_m, len(idx))
    out = np.empty(len(idx), dtype=POINT_DTYPE)
    d = np.take(d_lidar.reshape(-1, 3), idx, axis=0)
    out["x"], out["y"], out["z"] = (d * noisy[:, None]).T
    # VLP-16 calibrated reflectivity: 0..100 diffuse (Lambertian return), 101..255 retro-reflectors
    intensity = np.where(refl > 1.0, 100.0 + 155.0 * np.clip(refl - 1.0, 0.0, 1.0), 100.0 * refl * cos_inc)
    out["intensity"] = np.round(np.clip(intensity + gen.normal(0.0, 1.0, len(idx)), 0.0, 255.0))
    out["ring"] = (idx % B).astype(np.uint16)
    out["time"] = times.reshape(-1)[idx]
    return out
