"""LiDAR odometry: the camera's motion between consecutive frames from their scans, for the particle
filter's prediction (:meth:`~fusionloc.reloc.particle_filter.ParticleFilter.step` ``motion=``).

Each scan (camera frame) is voxel downsampled and registered to the previous scan, with its
normals (Open3D's PCA), by point-to-plane ICP (:func:`~fusionloc.reloc.icp.point_to_plane`, Chen &
Medioni 1992) from the constant-velocity guess. The ICP is the project's own rather than Open3D's
``registration_icp``: Open3D sums its normal equations in parallel in an order that changes from
run to run, and the same two scans registered twice differed by up to 4 cm (simulated demo drive),
so no evaluation that used the odometry could be repeated.
The registration maps the current scan into the previous camera frame, p_prev = T_prev_cur p_cur,
so that T_world_cur = T_world_prev T_prev_cur. A scan's points are measured over a sweep whose
start varies against the frame's stamp, so each is first moved to the stamp with the camera's
twist (first order, p' = p + (ω × p + v) dt): the previous pair's for the previous scan, and for
the current one the registration's own, found in ``passes`` rounds of register-then-deskew.
Without it a 5 m/s drive with sweeps ±0.04 s off the stamps gives 0.2 m errors per 2.3 m step;
with it 0.02 m (simulated demo drive).

ICP converges only near its guess: at a U-turn a frame can turn 30° more than the last pair did.
When the registration from the guess fails the fitness gate it is started again from the guess
turned about the camera's vertical axis (its y, the optical frame's down) by each of
``yaw_hypotheses_deg``, and the one with the highest fitness is kept.

A registration is refused (None: the filter falls back on its constant-velocity motion for that
frame) when its fitness (fraction of points with a correspondence) is below ``min_fitness``, or it
implies a speed above ``max_speed_m_s`` or a turn rate above ``max_turn_deg_s``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.transforms import from_rotvec, to_rotvec
from fusionloc.errors import FilterError
from fusionloc.reloc.icp import PlaneTarget, point_to_plane
from fusionloc.reloc.lidar_map import estimate_normals
from fusionloc.reloc.map_likelihood import deskew_camera_points, voxel_subsample
from fusionloc.reloc.particle_filter import Scan

Array = NDArray[np.float64]


@dataclass(frozen=True)
class OdometryConfig:
    """Scan-to-scan registration settings and gates."""

    voxel_m: float = 0.3
    max_points: int = 4000
    normal_radius_m: float = 1.0
    max_correspondence_m: float = 1.0
    iterations: int = 30
    passes: int = 2
    yaw_hypotheses_deg: tuple[float, ...] = (-45.0, -30.0, -15.0, 15.0, 30.0, 45.0)
    min_fitness: float = 0.5
    max_speed_m_s: float = 30.0
    max_turn_deg_s: float = 90.0

    def __post_init__(self) -> None:
        for name in ("voxel_m", "normal_radius_m", "max_correspondence_m", "max_speed_m_s", "max_turn_deg_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise FilterError(f"odometry {name}: expected a finite value > 0, got {value}")
        if self.max_points < 10 or self.iterations < 1 or self.passes < 1:
            raise FilterError(f"odometry: expected max_points >= 10, iterations >= 1 and passes >= 1, got "
                              f"{self.max_points}, {self.iterations} and {self.passes}")
        if not 0 < self.min_fitness <= 1:
            raise FilterError(f"odometry min_fitness: expected in (0, 1], got {self.min_fitness}")


class ScanOdometry:
    """Streaming scan-to-scan odometry: :meth:`step` with each frame's scan, in stamp order."""

    def __init__(self, config: OdometryConfig | None = None) -> None:
        self.config = config or OdometryConfig()
        self._previous: PlaneTarget | None = None  # the last step's deskewed points, with normals
        self._last_stamp_ns: int | None = None
        self._twist = np.zeros(6)  # [ω, v] of the camera in its own frame (rad/s, m/s), from the last registration

    def reset(self) -> None:
        """Forget the previous scan: the next one starts a new chain of registrations."""
        self._previous, self._twist = None, np.zeros(6)

    def _deskewed_points(self, scan: Scan, twist: Array) -> Array:
        """The scan's points, voxel downsampled, each moved to the frame's stamp with ``twist`` [ω, v]."""
        c = self.config
        points = deskew_camera_points(np.asarray(scan[0], dtype=np.float64), scan[1], twist[3:], twist[:3], np.eye(3))
        return points[voxel_subsample(points, c.voxel_m, c.max_points, np.random.default_rng(0))]

    def _target(self, points_cam: Array) -> PlaneTarget:
        return PlaneTarget(points_cam, estimate_normals(points_cam, self.config.normal_radius_m))

    def step(self, scan: Scan | None, stamp_ns: int) -> Array | None:
        """T_prev_cur (4,4) from the previous frame's camera to this one's, or None (first frame, no
        scan, or a registration the gates refuse; the next frame is then registered to this one)."""
        c = self.config
        stamp_ns = int(stamp_ns)
        previous, previous_stamp = self._previous, self._last_stamp_ns  # a cloud is always the last step's
        if previous_stamp is not None and stamp_ns <= previous_stamp:
            raise FilterError(f"odometry stamps must increase, got {stamp_ns} after {previous_stamp}")
        self._last_stamp_ns = stamp_ns
        if scan is None or len(scan[0]) < 10:
            self.reset()
            return None
        twist = self._twist
        if previous is None or previous_stamp is None:
            self._previous = self._target(self._deskewed_points(scan, twist))
            return None
        dt_s = (stamp_ns - previous_stamp) * 1e-9

        def register(points: Array, guess: Array) -> tuple[Array, float]:
            T, fitness, _ = point_to_plane(points, previous, guess, c.iterations, c.max_correspondence_m)
            return T, fitness

        T = from_rotvec(twist[:3] * dt_s, twist[3:] * dt_s)  # the constant-velocity guess
        for k in range(c.passes):
            points = self._deskewed_points(scan, twist)
            guess = T
            T, fitness = register(points, guess)
            if k == 0 and fitness < c.min_fitness:  # restart from the guess turned about the vertical
                turned = [register(points, from_rotvec([0.0, math.radians(yaw), 0.0]) @ guess)
                          for yaw in c.yaw_hypotheses_deg]
                T, fitness = max([(T, fitness), *turned], key=lambda r: r[1])
            twist = np.concatenate(to_rotvec(T)) / dt_s
        self._previous = self._target(points)
        speed, turn = np.linalg.norm(twist[3:]), math.degrees(np.linalg.norm(twist[:3]))
        if fitness < c.min_fitness or speed > c.max_speed_m_s or turn > c.max_turn_deg_s:
            self._twist = np.zeros(6)
            return None
        self._twist = twist
        return T


def registered(motions: Array) -> NDArray[np.bool_]:
    """Which frames (N,) of :func:`scan_odometry`'s motions (N,4,4) have a registration (no NaN)."""
    return np.asarray(np.isfinite(motions).reshape(len(motions), -1).all(axis=1), dtype=bool)


def scan_odometry(scans: Iterable[Scan | None], stamps_ns: NDArray[np.int64],
                  config: OdometryConfig | None = None) -> Array:
    """T_prev_cur (N,4,4) of each frame; NaN for the first frame and where the registration was refused."""
    odometry = ScanOdometry(config)
    out = np.full((len(stamps_ns), 4, 4), np.nan)
    count = 0
    for i, scan in enumerate(scans):
        if i >= len(stamps_ns):
            raise FilterError(f"scans: more scans than the {len(stamps_ns)} stamps")
        T = odometry.step(scan, int(stamps_ns[i]))
        if T is not None:
            out[i] = T
        count += 1
    if count != len(stamps_ns):
        raise FilterError(f"scans: {count} scans for {len(stamps_ns)} stamps")
    return out
