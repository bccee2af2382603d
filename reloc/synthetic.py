"""Synthetic camera trajectories and noisy pose measurements with known ground truth.

Used to test and benchmark the particle filter: a vehicle-like drive (smoothly varying speed and
yaw rate, camera looking forward) and regressor-like measurements (Gaussian noise plus a fraction
of gross outliers, or a slowly varying position bias: the errors of a CNN regressor persist over
neighbouring frames).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.transforms import R_BODY_OPTICAL
from fusionloc.reloc import quaternion as quat
from fusionloc.rng import RngLike, as_generator

Array = NDArray[np.float64]

# camera optical frame (x right, y down, z forward) in a body frame (x forward, y left, z up)


def vehicle_trajectory(frames: int, rate_hz: float = 10.0, speed_m_s: float = 8.0,
                       rng: RngLike = None) -> tuple[NDArray[np.int64], Array]:
    """(stamps_ns (N,), T_world_cam (N,4,4)) of a car-mounted camera on a planar drive.

    Speed varies by ±25 % and the yaw rate by up to 0.15 rad/s, both smoothly (sums of slow sines).
    """
    g = as_generator(rng)
    dt = 1.0 / rate_hz
    t = np.arange(frames) * dt
    phases = g.uniform(0, 2 * np.pi, 4)
    speed = speed_m_s * (1.0 + 0.25 * np.sin(0.15 * t + phases[0]))
    yaw_rate = 0.1 * np.sin(0.2 * t + phases[1]) + 0.05 * np.sin(0.07 * t + phases[2])
    yaw = phases[3] + np.concatenate([[0.0], np.cumsum(yaw_rate[:-1] * dt)])
    step = np.stack([np.cos(yaw), np.sin(yaw), np.zeros(frames)], axis=1) * (speed * dt)[:, None]
    position = np.concatenate([np.zeros((1, 3)), np.cumsum(step[:-1], axis=0)])
    T = np.tile(np.eye(4), (frames, 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    R_world_body = np.zeros((frames, 3, 3))
    R_world_body[:, 0, 0], R_world_body[:, 0, 1] = c, -s
    R_world_body[:, 1, 0], R_world_body[:, 1, 1] = s, c
    R_world_body[:, 2, 2] = 1.0
    T[:, :3, :3] = R_world_body @ R_BODY_OPTICAL
    T[:, :3, 3] = position + [0.0, 0.0, 1.5]
    stamps_ns = np.round(t * 1e9).astype(np.int64) + 1_000_000_000
    return stamps_ns, T


def noisy_measurements(T_world_cam: Array, position_std_m: float, rotation_std_rad: float,
                       outlier_fraction: float = 0.0, outlier_std_m: float = 30.0,
                       rng: RngLike = None) -> tuple[Array, NDArray[np.bool_]]:
    """Measured poses (N,4,4) and the outlier mask (N,): Gaussian position and rotation-vector noise,
    and ``outlier_fraction`` of frames displaced by N(0, ``outlier_std_m``²) per axis."""
    g = as_generator(rng)
    n = len(T_world_cam)
    out = np.array(T_world_cam, dtype=np.float64)
    out[:, :3, 3] += g.normal(0.0, position_std_m, (n, 3))
    noise_q = quat.exp_rotvec(g.normal(0.0, rotation_std_rad, (n, 3)))
    out[:, :3, :3] = quat.to_matrix(noise_q) @ out[:, :3, :3]
    outliers = g.random(n) < outlier_fraction
    out[outliers, :3, 3] += g.normal(0.0, outlier_std_m, (int(outliers.sum()), 3))
    return out, outliers


def biased_measurements(stamps_ns: NDArray[np.int64], T_world_cam: Array, bias_std_m: float, correlation_s: float,
                        position_std_m: float, rng: RngLike = None) -> Array:
    """Measured poses (N,4,4) whose positions carry a first-order autoregressive bias per axis,
    b_k = a b_{k-1} + sqrt(1 - a^2) N(0, bias_std_m^2) with a = exp(-dt / correlation_s), plus white
    Gaussian noise of ``position_std_m``; orientations are exact."""
    g = as_generator(rng)
    n = len(T_world_cam)
    decay = np.exp(-np.diff(np.asarray(stamps_ns, dtype=np.float64) * 1e-9) / correlation_s)
    bias = np.empty((n, 3))
    bias[0] = g.normal(0.0, bias_std_m, 3)
    for k in range(1, n):
        a = decay[k - 1]
        bias[k] = a * bias[k - 1] + np.sqrt(1.0 - a * a) * g.normal(0.0, bias_std_m, 3)
    out = np.array(T_world_cam, dtype=np.float64)
    out[:, :3, 3] += bias + g.normal(0.0, position_std_m, (n, 3))
    return out
