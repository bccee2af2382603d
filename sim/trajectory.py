"""Rig trajectories of the simulator: loop drives along the avenue and static calibration-board poses.

API:

- ``LoopDrive`` / ``loop_drive(length_m, rng)``: a stadium-shaped loop, out along the right-hand
  lane (y = -1.75 m, heading +x), a U-turn, back along the other lane, a U-turn, with a per-run
  lateral offset (``lateral_offset_m``, + = left of the driving direction) and a speed profile
  (base speed with a slow sinusoidal variation, braking to a lateral-acceleration limit before
  each U-turn). ``LoopDrive.poses(times_s) -> (K,4,4) T_map_base``; base_link sits on the road;
  ``LoopDrive.seconds_to_cover(distance_m)`` (a whole loop is ``perimeter_m``).
- ``SweepPose`` / ``sweep_poses(n, rng)``: board placements for a calibration sweep, each a
  distance (1.5 .. 4 m), tilt, yaw and offset in front of the LiDAR, ``SweepPose.T_lidar_board``
  (facing the rig, so the camera, looking the same way, sees it too).
- ``static_pose(x_m, y_m, yaw_rad) -> T_map_base``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from fusionloc.calib.transforms import R_BODY_OPTICAL, make_transform
from fusionloc.config import config_to_dict
from fusionloc.errors import SimulationError
from fusionloc.rng import RngLike, as_generator
from fusionloc.sim.campus import LANE_Y_M

Array = NDArray[np.float64]
TURN_MARGIN_M = 8.0       # the U-turns sit this far inside the avenue ends
SPEED_GRID_S = 0.005      # integration step of the speed profile


def static_pose(x_m: float, y_m: float, yaw_rad: float = 0.0) -> Array:
    """``T_map_base`` (4,4) of a rig standing on the road at (x, y) heading ``yaw_rad``."""
    R = Rotation.from_euler("z", yaw_rad).as_matrix()
    return make_transform(R, (x_m, y_m, 0.0))


@dataclass(frozen=True)
class LoopDrive:
    """A loop drive; see the module docstring. Speeds in m/s, accelerations in m/s^2."""

    x_start_m: float
    x_end_m: float
    lateral_offset_m: float
    start_arclength_m: float
    base_speed_mps: float
    speed_variation: float       # relative amplitude of the sinusoidal speed change
    speed_period_s: float
    speed_phase_rad: float
    lateral_accel_mps2: float = 1.5
    brake_mps2: float = 1.5
    _grid: dict[str, Array] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        if not (abs(self.lateral_offset_m) < LANE_Y_M - 0.5):
            raise SimulationError(f"lateral_offset_m: expected |offset| < {LANE_Y_M - 0.5} m, "
                                  f"got {self.lateral_offset_m}")
        if not (self.x_end_m - self.x_start_m > 10.0):
            raise SimulationError("loop: the straight must be longer than 10 m")
        if not (0.5 <= self.base_speed_mps <= 30.0):
            raise SimulationError(f"base_speed_mps: expected 0.5 .. 30 m/s, got {self.base_speed_mps}")

    @property
    def radius_m(self) -> float:
        return LANE_Y_M - self.lateral_offset_m

    @property
    def straight_m(self) -> float:
        return self.x_end_m - self.x_start_m

    @property
    def perimeter_m(self) -> float:
        return 2 * self.straight_m + 2 * np.pi * self.radius_m

    def arclength(self, times_s: ArrayLike) -> Array:
        """Distance travelled (K,) at ``times_s`` (seconds from the start, >= 0)."""
        t = np.asarray(times_s, dtype=np.float64)
        t_max = float(np.max(t, initial=0.0))
        grid = self._grid
        if "t" not in grid or grid["t"][-1] < t_max:
            n = int(np.ceil((t_max + 1.0) / SPEED_GRID_S)) + 1
            times = np.arange(n, dtype=np.float64) * SPEED_GRID_S
            v_profile = self.base_speed_mps * (1 + self.speed_variation * np.sin(
                2 * np.pi * times / self.speed_period_s + self.speed_phase_rad))
            v_turn = float(np.sqrt(self.lateral_accel_mps2 * self.radius_m))
            half = self.straight_m + np.pi * self.radius_m   # one straight and one U-turn
            s = np.zeros(n)
            v = min(float(v_profile[0]), v_turn)
            for i in range(1, n):
                u = (s[i - 1] + self.start_arclength_m) % half
                to_turn = self.straight_m - u if u < self.straight_m else 0.0
                # brake so the speed is down to v_turn where the turn starts: v^2 = v_turn^2 + 2 a d
                v_goal = min(float(v_profile[i]), (v_turn**2 + 2 * self.brake_mps2 * to_turn) ** 0.5)
                v = min(v_goal, v + self.brake_mps2 * SPEED_GRID_S)
                s[i] = s[i - 1] + v * SPEED_GRID_S
            grid["t"], grid["s"] = times, s
        return np.interp(t, grid["t"], grid["s"])

    def seconds_to_cover(self, distance_m: float) -> float:
        """Seconds from the start until ``distance_m`` has been driven."""
        # the slowest speed is the lower of the U-turn speed and the speed profile's minimum
        v_min = min(float(np.sqrt(self.lateral_accel_mps2 * self.radius_m)),
                    self.base_speed_mps * (1 - self.speed_variation))
        times = np.arange(0.0, distance_m / v_min + 1.0, SPEED_GRID_S)
        return float(np.interp(distance_m, self.arclength(times), times))

    def poses(self, times_s: ArrayLike) -> Array:
        """``T_map_base`` (K,4,4) at ``times_s`` (K,) seconds from the start of the drive."""
        s = np.mod(np.atleast_1d(self.arclength(times_s)) + self.start_arclength_m, self.perimeter_m)
        R, S1, S2 = self.radius_m, self.straight_m, np.pi * self.radius_m
        x, y, yaw = np.empty_like(s), np.empty_like(s), np.empty_like(s)
        legs = [s < S1, (s >= S1) & (s < S1 + S2), (s >= S1 + S2) & (s < 2 * S1 + S2), s >= 2 * S1 + S2]
        u = s[legs[0]]
        x[legs[0]], y[legs[0]], yaw[legs[0]] = self.x_start_m + u, -R, 0.0
        phi = -np.pi / 2 + (s[legs[1]] - S1) / R
        x[legs[1]], y[legs[1]], yaw[legs[1]] = self.x_end_m + R * np.cos(phi), R * np.sin(phi), phi + np.pi / 2
        u = s[legs[2]] - S1 - S2
        x[legs[2]], y[legs[2]], yaw[legs[2]] = self.x_end_m - u, R, np.pi
        phi = np.pi / 2 + (s[legs[3]] - 2 * S1 - S2) / R
        x[legs[3]], y[legs[3]], yaw[legs[3]] = self.x_start_m + R * np.cos(phi), R * np.sin(phi), phi + np.pi / 2
        T = np.tile(np.eye(4), (len(s), 1, 1))
        T[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
        T[:, 0, 3], T[:, 1, 3] = x, y
        return T


def loop_drive(length_m: float, rng: RngLike = None) -> LoopDrive:
    """A loop drive through an avenue of ``length_m`` with a random offset and speed profile."""
    gen = as_generator(rng)
    return LoopDrive(
        x_start_m=TURN_MARGIN_M, x_end_m=float(length_m) - TURN_MARGIN_M,
        lateral_offset_m=float(gen.uniform(-0.6, 0.6)), start_arclength_m=float(gen.uniform(0.0, 20.0)),
        base_speed_mps=float(gen.uniform(4.0, 7.0)), speed_variation=float(gen.uniform(0.05, 0.2)),
        speed_period_s=float(gen.uniform(15.0, 40.0)), speed_phase_rad=float(gen.uniform(0.0, 2 * np.pi)))


# board axes in the LiDAR frame when the board faces the rig: x right (-y), y down (-z), z away (+x)
R_LIDAR_BOARD_FACING = R_BODY_OPTICAL


@dataclass(frozen=True)
class SweepPose:
    """One board placement in front of the LiDAR; ``distance_m`` along the LiDAR's forward axis."""

    distance_m: float
    tilt_rad: float      # about the board's x axis (top towards / away from the rig)
    yaw_rad: float       # about the board's y axis
    offset_x_m: float    # to the rig's right
    offset_y_m: float    # downwards

    @property
    def T_lidar_board(self) -> Array:
        R = R_LIDAR_BOARD_FACING @ Rotation.from_euler("xy", [self.tilt_rad, self.yaw_rad]).as_matrix()
        return make_transform(R, R_LIDAR_BOARD_FACING @ np.array([self.offset_x_m, self.offset_y_m, 0.0])
                              + np.array([self.distance_m, 0.0, 0.0]))

    def to_dict(self) -> dict[str, float]:
        return config_to_dict(self)


def sweep_poses(n: int, rng: RngLike = None, *, min_distance_m: float = 1.5, max_distance_m: float = 4.0,
                max_tilt_deg: float = 12.0, max_yaw_deg: float = 30.0) -> list[SweepPose]:
    """``n`` board placements: distances spread over the range, random tilt, yaw and offset.

    The default tilt keeps the holes of the default board at least 3 VLP-16 rings tall out to 4 m
    (0.44 m * cos 12 deg > 3 * 4 m * tan 2 deg).
    """
    if n < 1:
        raise SimulationError(f"poses: expected at least 1 board pose, got {n}")
    gen = as_generator(rng)
    # stratified distances so that every sweep covers near and far
    edges = np.linspace(min_distance_m, max_distance_m, n + 1)
    distances = gen.permutation(gen.uniform(edges[:-1], edges[1:]))
    poses = []
    for d in distances:
        poses.append(SweepPose(float(d), float(np.radians(gen.uniform(-max_tilt_deg, max_tilt_deg))),
                               float(np.radians(gen.uniform(-max_yaw_deg, max_yaw_deg))),
                               float(gen.uniform(-0.1, 0.1) * d), float(gen.uniform(-0.05, 0.05) * d)))
    return poses
