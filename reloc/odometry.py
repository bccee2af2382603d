"""LiDAR odometry: the camera's motion between consecutive frames from their scans, for the particle
filter's prediction (:meth:`~fusionloc.reloc.particle_filter.ParticleFilter.step` ``motion=``).

Each scan (camera frame) is voxel downsampled and registered to the previous scan by Open3D's
point-to-plane ICP (``registration_icp``, Chen & Medioni 1992) from the constant-velocity guess.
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
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.transforms import from_rotvec, to_rotvec
from fusionloc.errors import FilterError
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
        self._previous: Any = None  # the last step's deskewed cloud (open3d.geometry.PointCloud, with normals)
        self._last_stamp_ns: int | None = None
        self._twist = np.zeros(6)  # [ω, v] of the camera in its own frame (rad/s, m/s), from the last registration

    def reset(self) -> None:
        """Forget the previous scan: the next one starts a new chain of registrations."""
        self._previous, self._twist = None, np.zeros(6)

    def _deskewed_cloud(self, scan: Scan, twist: Array) -> Any:
        """The scan's cloud with every point moved to the frame's stamp with ``twist`` [ω, v]."""
        points = np.asarray(scan[0], dtype=np.float64)
        return self._cloud(deskew_camera_points(points, scan[1], twist[3:], twist[:3], np.eye(3)))

    def _cloud(self, points_cam: Array) -> Any:
        import open3d as o3d

        c = self.config
        keep = voxel_subsample(points_cam, c.voxel_m, c.max_points, np.random.default_rng(0))
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_cam[keep]))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=c.normal_radius_m, max_nn=20))
        return cloud

    def step(self, scan: Scan | None, stamp_ns: int) -> Array | None:
        """T_prev_cur (4,4) from the previous frame's camera to this one's, or None (first frame, no
        scan, or a registration the gates refuse; the next frame is then registered to this one)."""
        import open3d as o3d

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
            self._previous = self._deskewed_cloud(scan, twist)
            return None
        dt_s = (stamp_ns - previous_stamp) * 1e-9

        def register(cloud: Any, guess: Array) -> Any:
            return o3d.pipelines.registration.registration_icp(
                cloud, previous, c.max_correspondence_m, guess,
                o3d.pipelines.registration.TransformationEstimationPointToPlane(),
                o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=c.iterations))

        T = from_rotvec(twist[:3] * dt_s, twist[3:] * dt_s)  # the constant-velocity guess
        for k in range(c.passes):
            cloud = self._deskewed_cloud(scan, twist)
            result = register(cloud, T)
            if k == 0 and result.fitness < c.min_fitness:  # restart from the guess turned about the vertical
                turned = [register(cloud, from_rotvec([0.0, math.radians(yaw), 0.0]) @ T)
                          for yaw in c.yaw_hypotheses_deg]
                result = max([result, *turned], key=lambda r: r.fitness)
            T = np.asarray(result.transformation)
            twist = np.concatenate(to_rotvec(T)) / dt_s
        self._previous = cloud
        speed, turn = np.linalg.norm(twist[3:]), math.degrees(np.linalg.norm(twist[:3]))
        if result.fitness < c.min_fitness or speed > c.max_speed_m_s or turn > c.max_turn_deg_s:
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
