"""A synthetic road for the map stage's tests and benchmarks: a map of surface points, drives with
known camera poses (straight, or out, a U-turn and back) and scans taken from the map (no
occlusion), all with ground truth."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from fusionloc.calib.transforms import from_rotvec, invert

# camera optical frame (x right, y down, z forward) of a camera looking along world +x, 1.9 m up
R_WORLD_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
STEP_NS = 100_000_000


def box_road(rng: np.random.Generator, length: float = 90.0) -> NDArray[np.float64]:
    """Surface points (N,3) every 0.15 m: the ground and boxes of random size 2-6 m apart along x on
    both sides of the road (their faces across the road fix the position along it)."""
    x, y = np.meshgrid(np.arange(0, length, 0.15), np.arange(-8, 8, 0.15))
    parts = [np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])]
    for px in np.cumsum(rng.uniform(2.0, 6.0, 45)):
        if px >= length:
            break
        size = rng.uniform([0.5, 0.5, 1.0], [2.0, 2.0, 4.0])
        corner = np.array([px, rng.choice([-1.0, 1.0]) * rng.uniform(3.0, 6.0), 0.0])
        grid_u, grid_v = np.meshgrid(np.arange(0, 1, 0.15 / size.min()), np.arange(0, 1, 0.15 / size.min()))
        u, v = grid_u.ravel(), grid_v.ravel()
        for axis in range(3):
            a, b = [k for k in range(3) if k != axis]
            for side in (0.0, 1.0):
                face = np.empty((len(u), 3))
                face[:, axis], face[:, a], face[:, b] = side, u, v
                parts.append(corner + face * size)
    return np.concatenate(parts)


def drive(frames: int, jump_at: int | None = None, jump_m: float = 0.0) -> NDArray[np.float64]:
    """True camera poses (N,4,4): 5 m/s along x at 10 Hz with a gentle weave; optionally teleported."""
    T = np.tile(np.eye(4), (frames, 1, 1))
    for i in range(frames):
        x = 10.0 + 0.5 * i + (jump_m if jump_at is not None and i >= jump_at else 0.0)
        T[i, :3, :3] = from_rotvec([0.0, 0.0, 0.05 * np.sin(0.2 * i)])[:3, :3] @ R_WORLD_CAM
        T[i, :3, 3] = [x, 1.0 * np.sin(0.1 * i), 1.9]
    return T


def scans_at(map_points: NDArray[np.float64], tree: cKDTree, T_world_cam: NDArray[np.float64], rng: np.random.Generator,
             points: int = 3000) -> list[tuple[NDArray[np.float64], None]]:
    """Scans (camera frame): map points within 30 m of each pose, the ground only within 10 m (as a
    VLP-16's rings), 1 cm noise."""
    out = []
    for T in T_world_cam:
        near = map_points[tree.query_ball_point(T[:3, 3], 30.0)]
        near = near[(near[:, 2] > 0.05) | (np.linalg.norm(near[:, :2] - T[:2, 3], axis=1) < 10.0)]
        near = near[rng.choice(len(near), min(points, len(near)), replace=False)]
        near = near + rng.normal(0, 0.01, near.shape)
        T_cam_world = invert(T)
        out.append((near @ T_cam_world[:3, :3].T + T_cam_world[:3, 3], None))
    return out




def u_turn_drive(frames: int) -> NDArray[np.float64]:
    """True camera poses (N,4,4) at 10 Hz: 5 m/s along x for 40 m, a U-turn of radius 8 m, and back."""
    T = np.tile(np.eye(4), (frames, 1, 1))
    straight, radius = 40.0, 8.0
    arc = np.pi * radius
    for i, d in enumerate(0.5 * np.arange(frames)):  # arc length (m)
        if d < straight:
            x, y, yaw = d, 0.0, 0.0
        elif d < straight + arc:
            phi = (d - straight) / radius
            x, y, yaw = straight + radius * np.sin(phi), radius - radius * np.cos(phi), phi
        else:
            x, y, yaw = straight - (d - straight - arc), 2.0 * radius, np.pi
        T[i, :3, :3] = from_rotvec([0.0, 0.0, yaw])[:3, :3] @ R_WORLD_CAM
        T[i, :3, 3] = [x, y, 1.9]
    return T


def relative_motions(T_world_cam: NDArray[np.float64]) -> NDArray[np.float64]:
    """Each frame's true motion T_prev_cur (N,4,4) of poses (N,4,4); NaN for the first frame, as odometry has none."""
    motions = np.full(T_world_cam.shape, np.nan)
    motions[1:] = np.einsum("nij,njk->nik", np.linalg.inv(T_world_cam[:-1]), T_world_cam[1:])
    return motions
