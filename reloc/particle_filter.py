"""Particle filter over 6-DOF camera poses (Jo et al. 2019, Algorithm 1), vectorised numpy.

Each particle carries a position (m), an orientation quaternion (x y z w), a linear velocity
(m/s) and an angular velocity (rad/s), all in the world frame. One step:

1. predict: constant-velocity motion (Algorithm 1, line 6) driven by white linear and angular
   acceleration noise, so the position and orientation process noise are set separately, plus an
   optional random walk of the position itself (``position_noise_m``); or, where the frame comes
   with a measured motion T_prev_cur (LiDAR odometry, :mod:`fusionloc.reloc.odometry`), each
   particle moves by it in its own camera frame with the odometry's noise;
2. weight: wᵢ ∝ exp(-‖P̂ₜ - xᵢ‖² / 2σ²) with the regressed pose P̂ₜ (line 7), in log space;
   the position and quaternion parts may have separate scales;
3. estimate: weighted mean position, Markley quaternion average, 6x6 covariance;
4. resample: systematic, every step (the paper) or when the effective sample size < N/2.

Robustness beyond the paper: a measurement farther than the gate from every particle is an
outlier and is not applied; so is one whose likelihood underflows for every particle
(``degenerate``). After ``recovery_after`` such measurements in a row a fraction of the particles
is re-seeded around the latest measurement (``reseed``), which recovers from a kidnapping.
A missing or NaN measurement predicts only.

With a map (:class:`~fusionloc.reloc.map_likelihood.MapModel`) each step also weighs the particles by
how the frame's scan fits the map, and the CNN only seeds: at the first CNN pose and after
the map's ``lost_frames`` frames in a row whose scan fits the map poorly at the estimate (``lost``),
``init_candidates`` x N candidates are drawn around the latest CNN pose and, when the map has a
route, along it; the scan's likelihood resamples them to N particles. A CNN pose far from the
particles does not make the filter lost: in another season the CNN can be tens of metres off
while the scan fits. But a scan can also fit a look-alike place, so after the map's
``far_frames`` frames in a row whose CNN pose lies beyond the gate of every particle (``far``)
the scan is tried around the CNN pose: when some of ``init_candidates`` x N draws there fit it
(coarse field) by more than ``far_margin`` better than the estimate, the particles are drawn
again as when lost. The CNN's likelihood is applied (with its sigmas) truncated at the gate: a
particle beyond the gate is weighed as one on it, so that a CNN far off does not drag the
particles off the fit. A frame whose scan has no point inside the map's grid (``offmap``) is
weighed by the CNN alone. An accepted ICP refinement of the estimate moves the particles onto it
and corrects their velocities (:meth:`ParticleFilter.correct`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusionloc.calib.transforms import check_shape
from fusionloc.config import config_from_dict, config_to_dict
from fusionloc.errors import FilterError
from fusionloc.reloc import quaternion as quat
from fusionloc.reloc.map_likelihood import MapModel, deskew_camera_points, voxel_subsample
from fusionloc.rng import RngLike, as_generator

Array = NDArray[np.float64]

# Rows of the component-major (13, N) particle state: each component is a contiguous row.
POS, QUAT, VEL, ANG = slice(0, 3), slice(3, 7), slice(7, 10), slice(10, 13)
STATE_DIM = 13

LOG_UNDERFLOW = math.log(np.finfo(np.float64).tiny)  # below this exp() is 0 in float64

EVENTS = ("init", "update", "predict", "outlier", "degenerate", "reseed", "waiting", "map", "lost", "offmap", "far")

# a frame's scan for the map model: points (M,3) in the camera frame and each point's time (M,) in s
# after the frame's stamp, or None when the cloud has no per-point times
Scan = tuple[Array, Array | None]


@dataclass(frozen=True)
class FilterConfig:
    """Particle filter settings. Noise values are standard deviations.

    Process noise is a random walk of the velocities: ``velocity_noise_m_s`` and
    ``angular_velocity_noise_rad_s`` are their standard deviations after one second (per √s).
    ``position_noise_m`` adds a random walk of the position (m per √s) beyond the constant-velocity
    motion: with a regressor whose errors persist for a second or more, it lets the filter follow
    the measurements instead of extrapolating a velocity learnt from a biased stretch.
    """

    particles: int = 1000
    sigma: float = 0.1  # paper: σ of the pose-vector likelihood
    sigma_position_m: float | None = None  # None: sigma
    sigma_orientation: float | None = None  # quaternion distance ‖q̂ - q‖ (≈ half-angle, rad); None: sigma
    velocity_noise_m_s: float = 1.0
    angular_velocity_noise_rad_s: float = 0.2
    position_noise_m: float = 0.0
    init_position_m: float = 0.5
    init_orientation_rad: float = 0.05
    init_velocity_m_s: float = 2.0
    init_angular_velocity_rad_s: float = 0.1
    resample: str = "always"  # "always" (the paper) or "ess" (when ESS < N/2)
    gate_position_m: float = 10.0  # a measurement farther from every particle is an outlier
    gate_orientation_deg: float = 60.0
    recovery_after: int = 5  # consecutive inconsistent measurements before re-seeding
    reseed_fraction: float = 0.5
    # a measured motion T_prev_cur (odometry) moves each particle with these noises, per camera axis:
    # a fraction of the step's translation, plus random walks of position (m per √s) and rotation (rad per √s);
    # and a frame predicted with it re-seeds after odometry_recovery_after inconsistent measurements in a row
    odometry_translation_fraction: float = 0.05
    odometry_position_noise_m: float = 0.2
    odometry_rotation_noise_rad: float = 0.01
    odometry_recovery_after: int = 10

    def __post_init__(self) -> None:
        if self.particles < 2:
            raise FilterError(f"particles: need at least 2, got {self.particles}")
        positive = ("sigma", "gate_position_m", "gate_orientation_deg")
        for name in positive:
            if not getattr(self, name) > 0:
                raise FilterError(f"{name}: expected > 0, got {getattr(self, name)}")
        for name in ("sigma_position_m", "sigma_orientation"):
            value = getattr(self, name)
            if value is not None and not (value > 0 and math.isfinite(value)):
                raise FilterError(f"{name}: expected a finite value > 0, got {value}")
        for name in ("velocity_noise_m_s", "angular_velocity_noise_rad_s", "position_noise_m", "init_position_m",
                     "init_orientation_rad", "init_velocity_m_s", "init_angular_velocity_rad_s",
                     "odometry_translation_fraction", "odometry_position_noise_m", "odometry_rotation_noise_rad"):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise FilterError(f"{name}: expected a finite value >= 0, got {value}")
        if self.resample not in ("always", "ess"):
            raise FilterError(f"resample: expected 'always' or 'ess', got {self.resample!r}")
        for name in ("recovery_after", "odometry_recovery_after"):
            if getattr(self, name) < 1:
                raise FilterError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if not 0 < self.reseed_fraction <= 1:
            raise FilterError(f"reseed_fraction: expected in (0, 1], got {self.reseed_fraction}")

    @property
    def sigma_p(self) -> float:
        return self.sigma if self.sigma_position_m is None else self.sigma_position_m

    @property
    def sigma_q(self) -> float:
        return self.sigma if self.sigma_orientation is None else self.sigma_orientation

    def to_dict(self) -> dict[str, object]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: object, source: str = "filter config") -> FilterConfig:
        return config_from_dict(cls, data, source, FilterError)


@dataclass(frozen=True)
class StepResult:
    """One filter step: the estimate ``T_world_cam`` (4,4), its covariance (6,6) over
    [position (m), rotation vector at the mean (rad)], the effective sample size and what happened."""

    T_world_cam: Array
    covariance: Array
    ess: float
    event: str
    events: tuple[str, ...] = field(default=())

    @property
    def reseeded(self) -> bool:
        return "reseed" in self.events


def systematic_resample(weights: Array, rng: np.random.Generator) -> NDArray[np.intp]:
    """Indices (N,) drawn by systematic resampling of normalised ``weights`` (N,), in ascending order.

    One uniform offset u ~ U[0,1): sample k takes the particle whose cumulative weight Cᵢ first
    exceeds (u + k) / N. Particle i is therefore drawn ⌈N Cᵢ - u⌉ - ⌈N Cᵢ₋₁ - u⌉ times, which is
    ⌊N wᵢ⌋ or ⌈N wᵢ⌉; counting instead of searching makes it O(N).
    """
    n = len(weights)
    edges = np.cumsum(weights)
    edges *= n
    edges -= rng.random()
    np.ceil(edges, out=edges)
    edges[-1] = n  # guard against rounding below the last position
    counts = np.diff(edges, prepend=0.0).astype(np.intp)
    return np.repeat(np.arange(n), counts)


class ParticleFilter:
    """Streaming filter: call :meth:`step` with each regressed pose (or None) and its stamp."""

    def __init__(self, config: FilterConfig | None = None, rng: RngLike = None,
                 map_model: MapModel | None = None) -> None:
        self.config = config or FilterConfig()
        self.map_model = map_model
        self.rng = as_generator(rng)
        c = self.config
        n = c.particles
        self.state = np.zeros((STATE_DIM, n))
        self.log_weights = np.zeros(n)
        self.weights = np.full(n, 1.0 / n)
        self.initialised = False
        self.last_stamp_ns: int | None = None
        self.last_dt_s = 0.0
        self.inconsistent_run = 0
        self.odometry_step = False  # whether the last prediction used a measured motion
        self.coarse_left = 0  # frames still weighed with the map's coarse field after a draw
        self.far_run = 0  # frames in a row whose CNN pose lay beyond the gate of every particle (with a map)
        self._process_std = np.repeat([c.velocity_noise_m_s, c.angular_velocity_noise_rad_s], 3)[:, None]
        self._init_std = np.repeat(
            [c.init_position_m, c.init_orientation_rad, c.init_velocity_m_s, c.init_angular_velocity_rad_s], 3
        )[:, None]
        self._inv_2sp2 = 1.0 / (2.0 * c.sigma_p**2)
        self._inv_2sq2 = 1.0 / (2.0 * c.sigma_q**2)
        self._gate_p2 = c.gate_position_m**2
        self._gate_dot = quat.min_abs_dot(c.gate_orientation_deg)
        self._position_noise = c.position_noise_m if map_model is None else map_model.config.position_noise_m
        seed_std = None if map_model is None else map_model.config.seed_position_std_m
        if seed_std is not None:
            self._init_std[0:3, 0] = seed_std
        if map_model is not None:  # a ground rig's vertical speed is a tenth of its horizontal one at most
            self._init_std[6:9, 0] = map_model.config.seed_velocity_m_s * np.array([1.0, 1.0, 0.1])

    # -- particle set ----------------------------------------------------------------------------
    def _draw(self, k: int, position: Array, quat_xyzw: Array, velocity: Array, angular: Array) -> Array:
        """``k`` states (13,k) around a pose with the initial spreads (Algorithm 1, line 4)."""
        noise = self.rng.standard_normal((12, k)) * self._init_std
        seeded = np.empty((STATE_DIM, k))
        seeded[POS] = position[:, None] + noise[0:3]
        seeded[QUAT] = quat.multiply(quat.exp_rotvec(noise[3:6].T), quat_xyzw).T
        seeded[VEL] = velocity[:, None] + noise[6:9]
        seeded[ANG] = angular[:, None] + noise[9:12]
        return seeded

    def _seed(self, rows: NDArray[np.intp] | slice, position: Array, quat_xyzw: Array,
              velocity: Array, angular: Array) -> None:
        """Draw particles ``rows`` around a pose with the initial spreads."""
        self.state[:, rows] = self._draw(self.state[:, rows].shape[1], position, quat_xyzw, velocity, angular)

    def _map_seed(self, position: Array, quat_xyzw: Array, points_cam: Array | None) -> None:
        """All particles from ``init_candidates`` x N candidates, drawn around the CNN pose and (the
        map's ``route_fraction``) along its route, resampled by the scan's likelihood with the wider
        ``init_truncation_m`` and the CNN's truncated at the gate; velocities around the current mean,
        or the route's."""
        assert self.map_model is not None
        c, n = self.map_model.config, self.config.particles
        velocity = self.state[VEL] @ self.weights if self.initialised else np.zeros(3)
        angular = self.state[ANG] @ self.weights if self.initialised else np.zeros(3)
        total = c.init_candidates * n
        route = self.map_model.route
        scanned = points_cam is not None and len(points_cam) > 0
        on_route = int(round(c.route_fraction * total)) if route is not None and scanned else 0
        candidates = self._draw(total - on_route, position, quat_xyzw, velocity, angular)
        if on_route:
            assert route is not None
            picked = self.rng.integers(0, len(route[0]), on_route)
            along = self._draw(on_route, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), velocity, angular)
            spread = c.route_spread_m * np.array([1.0, 1.0, 0.1])
            along[POS] = route[0][picked].T + self.rng.standard_normal((3, on_route)) * spread[:, None]
            turn = self.rng.standard_normal((on_route, 3)) * math.radians(c.route_spread_deg)
            along[QUAT] = quat.multiply(quat.exp_rotvec(turn), route[1][picked]).T  # the route's, turned a little
            along[VEL] += route[2][picked].T - velocity[:, None]
            candidates = np.concatenate([candidates, along], axis=1)
        loglik, _ = self._log_likelihood(position, quat_xyzw, candidates, truncated=scanned)
        if scanned:
            assert points_cam is not None
            loglik += self.map_model.log_likelihood(candidates[POS], candidates[QUAT], points_cam, coarse=True)[0]
        w = np.exp(loglik - loglik.max())
        edges = np.cumsum(w / w.sum())
        picks = np.searchsorted(edges, (self.rng.random() + np.arange(n)) / n)  # systematic, N of them
        self.state = candidates[:, np.minimum(picks, len(w) - 1)]
        self.coarse_left = c.coarse_frames
        self.log_weights = np.zeros(n)
        self.weights = np.full(n, 1.0 / n)

    def _predict(self, dt_s: float) -> None:
        """Constant-velocity motion (Algorithm 1, line 6) with velocity random walks (and the position's).

        Over dt the velocity changes by δv ~ N(0, σ² dt) and the pose moves by (v + δv/2) dt,
        the exact integral of a velocity ramping linearly from v to v + δv; likewise for rotation.
        """
        s = self.state
        dv = self.rng.standard_normal((6, s.shape[1]), dtype=np.float32) * (self._process_std * math.sqrt(dt_s))
        velocities = s[VEL.start:ANG.stop]  # linear and angular rows, (6, N)
        step = velocities + 0.5 * dv
        step *= dt_s
        s[POS] += step[0:3]
        if self._position_noise > 0:
            s[POS] += self.rng.standard_normal((3, s.shape[1]), dtype=np.float32) * np.float32(
                self._position_noise * math.sqrt(dt_s))
        velocities += dv
        q = quat.multiply(quat.exp_rotvec(step[3:6].T), s[QUAT].T)
        q_rows = q.T
        q_rows /= np.sqrt(np.einsum("ij,ij->j", q_rows, q_rows))
        s[QUAT] = q_rows

    def _predict_odometry(self, dt_s: float, T_prev_cur: Array) -> None:
        """Each particle composed with the measured motion: T_world_cur = T_world_prev · T_prev_cur · δ,
        δ drawn per particle from the odometry's noise in the camera frame; the velocities become the
        motion's, in the world frame, for the frames without odometry that follow."""
        c, s = self.config, self.state
        n = s.shape[1]
        t_rel = T_prev_cur[:3, 3]
        rotvec_rel = quat.log_rotvec(quat.from_matrix(T_prev_cur[:3, :3])[None, :])[0]
        root_dt = math.sqrt(dt_s)
        t_std = c.odometry_translation_fraction * float(np.linalg.norm(t_rel)) + c.odometry_position_noise_m * root_dt
        t_cam = t_rel[None, :] + self.rng.standard_normal((n, 3)) * t_std
        r_cam = rotvec_rel[None, :] + self.rng.standard_normal((n, 3)) * (c.odometry_rotation_noise_rad * root_dt)
        R_world_prev = quat.to_matrix(s[QUAT].T)  # (N,3,3)
        step_world = np.einsum("nij,nj->in", R_world_prev, t_cam)
        s[POS] += step_world
        s[VEL] = step_world / dt_s
        s[ANG] = np.einsum("nij,nj->in", R_world_prev, r_cam) / dt_s  # ω_world = R ω_cam
        q = quat.multiply(s[QUAT].T, quat.exp_rotvec(r_cam))  # q_world_cur = q_world_prev ⊗ q_prev_cur
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        s[QUAT] = q.T

    def _log_likelihood(self, position: Array, quat_xyzw: Array, state: Array | None = None,
                        truncated: bool = False) -> tuple[Array, bool]:
        """Per-particle log-likelihood and whether any particle lies inside the gate. ``truncated``:
        each squared distance is capped at the gate's, so that a particle beyond the gate is weighed
        as one on it (a measurement far off then moves no particle)."""
        s = self.state if state is None else state
        d = s[POS] - position[:, None]
        dp2 = np.einsum("ij,ij->j", d, d)
        absdot = np.abs(quat_xyzw @ s[QUAT])
        inside = bool(np.any((dp2 <= self._gate_p2) & (absdot >= self._gate_dot)))
        if truncated:
            dp2, absdot = np.minimum(dp2, self._gate_p2), np.maximum(absdot, self._gate_dot)
        # ‖q̂ - q‖² on the nearer hemisphere = 2 - 2|⟨q̂, q⟩|
        loglik = -(dp2 * self._inv_2sp2 + (2.0 - 2.0 * absdot) * self._inv_2sq2)
        return loglik, inside

    def _normalise(self) -> None:
        lw = self.log_weights
        lw -= lw.max()
        w = np.exp(lw)
        w /= w.sum()
        self.weights = w

    def _estimate(self) -> tuple[Array, Array]:
        """Weighted mean pose (4,4) and covariance (6,6) of [position, rotation vector]."""
        s, w = self.state, self.weights
        mean_p = s[POS] @ w
        mean_q = quat.average(s[QUAT].T, w)
        dev = np.empty((6, s.shape[1]))
        dev[0:3] = s[POS] - mean_p[:, None]
        # rotation of each particle relative to the mean, qᵢ ⊗ q̄⁻¹, as one 4x4 product
        dev[3:6] = quat.log_rotvec((quat.right_matrix(quat.conjugate(mean_q)) @ s[QUAT]).T).T
        cov = (dev * w) @ dev.T
        T = np.eye(4)
        T[:3, :3] = quat.to_matrix(mean_q)
        T[:3, 3] = mean_p
        return T, cov

    def _resample(self) -> None:
        idx = systematic_resample(self.weights, self.rng)
        self.state = self.state[:, idx]
        n = len(idx)
        self.log_weights = np.zeros(n)
        self.weights = np.full(n, 1.0 / n)

    def mean_velocity(self) -> tuple[Array, Array]:
        """Weighted mean linear (m/s) and angular (rad/s) velocity (3,) each, world frame."""
        return self.state[VEL] @ self.weights, self.state[ANG] @ self.weights

    def effective_sample_size(self) -> float:
        return float(1.0 / np.dot(self.weights, self.weights))

    # -- public ----------------------------------------------------------------------------------
    def step(self, T_world_cam_meas: ArrayLike | None, stamp_ns: int, scan: Scan | None = None,
             motion: ArrayLike | None = None) -> StepResult:
        """Advance to ``stamp_ns`` and apply the measured pose (4,4); None or NaN predicts only.
        With a map, ``scan`` is the frame's scan (points (M,3) in the camera frame, times (M,) s or None).
        ``motion`` is the camera's measured motion T_prev_cur (4,4) since the previous step (odometry);
        None or NaN: constant velocity."""
        position, quat_xyzw = self._measurement(T_world_cam_meas)
        return self.step_tq(position, quat_xyzw, stamp_ns, scan, motion)

    def step_tq(self, position: Array | None, quat_xyzw: Array | None, stamp_ns: int,
                scan: Scan | None = None, motion: ArrayLike | None = None) -> StepResult:
        """:meth:`step` with the measurement as position (3,) and unit quaternion (4,) x y z w."""
        stamp_ns = int(stamp_ns)
        measured = None if position is None or quat_xyzw is None else (position, quat_xyzw)
        if scan is not None and self.map_model is None:
            raise FilterError("scan: the filter has no map; give the ParticleFilter a map_model to use scans")
        if not self.initialised:
            if measured is None:
                nan = np.full((4, 4), np.nan)
                return StepResult(nan, np.full((6, 6), np.nan), 0.0, "waiting", ("waiting",))
            self.last_stamp_ns = stamp_ns
            if self.map_model is not None:
                self._map_seed(*measured, self._scan_points(scan))
                self.initialised = True
                return self._finish(("init",))
            zero = np.zeros(3)
            self._seed(slice(None), *measured, zero, zero)
            self.initialised = True
            self.log_weights[:] = 0.0
            return self._finish(("init",))

        assert self.last_stamp_ns is not None
        if stamp_ns <= self.last_stamp_ns:
            raise FilterError(f"stamp_ns: stamps must increase, got {stamp_ns} after {self.last_stamp_ns}")
        self.last_dt_s = (stamp_ns - self.last_stamp_ns) * 1e-9
        T_prev_cur = None if motion is None else check_shape(motion, (4, 4), "motion")
        self.odometry_step = T_prev_cur is not None and bool(np.all(np.isfinite(T_prev_cur)))
        if self.odometry_step:
            assert T_prev_cur is not None
            self._predict_odometry(self.last_dt_s, T_prev_cur)
        else:
            self._predict(self.last_dt_s)
        self.last_stamp_ns = stamp_ns
        if self.map_model is not None:
            return self._update_map(measured, self._scan_points(scan))
        if measured is None:
            self._normalise()
            return self._finish(("predict",))
        return self._update(*measured)

    def _update(self, position: Array, quat_xyzw: Array) -> StepResult:
        events: list[str] = []
        loglik, inside = self._log_likelihood(position, quat_xyzw)
        if inside and (self.log_weights + loglik).max() < LOG_UNDERFLOW:
            events.append("degenerate")  # every linear-domain weight would be 0
        elif not inside:
            events.append("outlier")
        if events:
            self.inconsistent_run += 1
            limit = self.config.odometry_recovery_after if self.odometry_step else self.config.recovery_after
            if self.inconsistent_run < limit:
                self._normalise()
                return self._finish(tuple(events))
            self._reseed(position, quat_xyzw)
            events.append("reseed")
            loglik, _ = self._log_likelihood(position, quat_xyzw)
        else:
            events.append("update")
        self.inconsistent_run = 0
        self.log_weights += loglik  # Algorithm 1, line 7, in log space
        self._normalise()
        return self._finish(tuple(events))

    def _scan_points(self, scan: Scan | None) -> Array | None:
        """The scan voxel-subsampled to at most ``scan_points`` points and motion-compensated to the
        frame's stamp with the particles' mean velocity (zero before the first step)."""
        if scan is None:
            return None
        assert self.map_model is not None
        c = self.map_model.config
        points = check_shape(scan[0], (None, 3), "scan points_cam")
        if not len(points):
            return points
        keep = voxel_subsample(points, c.scan_voxel_m, c.scan_points, self.rng)
        if scan[1] is None or not self.initialised:
            return points[keep]
        R = quat.to_matrix(quat.average(self.state[QUAT].T, self.weights))
        return deskew_camera_points(points[keep], np.asarray(scan[1])[keep], *self.mean_velocity(), R)

    def _update_map(self, measured: tuple[Array, Array] | None, points_cam: Array | None) -> StepResult:
        """Weigh by the scan's likelihood field and the CNN's pose; re-seed when lost (module docstring)."""
        assert self.map_model is not None
        events: list[str] = []
        loglik = np.zeros(self.config.particles)
        on_map = False
        if points_cam is not None and len(points_cam):
            coarse = self.coarse_left > 0
            self.coarse_left -= int(coarse)
            map_loglik, inside = self.map_model.log_likelihood(self.state[POS], self.state[QUAT], points_cam, coarse)
            on_map = bool(inside.max() > 0)
            if on_map:
                loglik += map_loglik
        if not on_map and points_cam is not None:
            events.append("offmap")
        if measured is not None:
            cnn_loglik, inside_gate = self._log_likelihood(*measured, truncated=on_map)
            loglik += cnn_loglik
            self.far_run = 0 if inside_gate else self.far_run + 1
            if not inside_gate:
                events.append("far")
        self.log_weights += loglik
        self._normalise()
        if on_map:
            assert points_cam is not None
            T, _ = self._estimate()
            fit = self.map_model.inlier_fraction(T, points_cam)
            lost = fit < self.map_model.config.lost_fraction
            self.inconsistent_run = self.inconsistent_run + 1 if lost else 0
            events.append("lost" if lost else "map")
        far_long = on_map and self.far_run >= self.map_model.config.far_frames
        if far_long:
            self.far_run = 0
        if measured is not None and (self.inconsistent_run >= self.map_model.config.lost_frames
                                     or (far_long and self._fits_better_near(*measured, points_cam))):
            self._map_seed(*measured, points_cam)
            self.inconsistent_run = self.far_run = 0
            events.append("reseed")

        if not events:
            events.append("predict" if measured is None else "update")
        elif events == ["offmap"]:
            events.append("predict" if measured is None else "update")
        return self._finish(tuple(events))

    def _fits_better_near(self, position: Array, quat_xyzw: Array, points_cam: Array | None) -> bool:
        """Whether the best of ``init_candidates`` x N draws around the CNN pose fits the scan (coarse
        field) by more than the map's ``far_margin`` better than the estimate does: a look-alike place."""
        assert self.map_model is not None and points_cam is not None
        c = self.map_model.config
        zero = np.zeros(3)
        candidates = self._draw(c.init_candidates * self.config.particles, position, quat_xyzw, zero, zero)
        near = self.map_model.log_likelihood(candidates[POS], candidates[QUAT], points_cam, coarse=True)[0].max()
        T, _ = self._estimate()
        here = self.map_model.log_likelihood(T[:3, 3, None], quat.from_matrix(T[:3, :3])[:, None], points_cam,
                                             coarse=True)[0][0]
        return bool(near > here + c.far_margin)

    def correct(self, T_estimate: Array, T_refined: Array) -> None:
        """Move every particle by the rigid correction C = T_refined · T_estimate⁻¹ (world frame; an
        accepted scan-to-map refinement of the estimate) and add the map's ``icp_velocity_gain`` times
        that correction per second of the last step to their velocities: a velocity off by δv left
        the prediction δv·dt off (an alpha-beta tracker's update with alpha = 1)."""
        assert self.map_model is not None
        R_c = T_refined[:3, :3] @ T_estimate[:3, :3].T
        t_c = T_refined[:3, 3] - R_c @ T_estimate[:3, 3]
        s = self.state
        s[POS] = R_c @ s[POS] + t_c[:, None]
        q_c = quat.from_matrix(R_c)
        s[QUAT] = quat.multiply(q_c[None, :], s[QUAT].T).T
        if self.last_dt_s > 0:
            gain = self.map_model.config.icp_velocity_gain / self.last_dt_s
            s[VEL] += gain * (T_refined[:3, 3] - T_estimate[:3, 3])[:, None]
            s[ANG] += gain * quat.log_rotvec(q_c[None, :])[0][:, None]

    def _reseed(self, position: Array, quat_xyzw: Array) -> None:
        """Replace the lowest-weight fraction of particles by draws around the measurement, with the
        mean linear velocity and, as at the first measurement, no angular velocity: a filter that took
        a turned outlier's spin would otherwise turn every re-seeded particle away again, and each
        re-seed would last one frame."""
        n = self.config.particles
        k = max(1, int(round(self.config.reseed_fraction * n)))
        rows = np.argsort(self.log_weights)[:k]
        velocity = self.state[VEL] @ self.weights
        self._seed(rows, position, quat_xyzw, velocity, np.zeros(3))
        self.log_weights[rows] = self.log_weights.max()

    def _finish(self, events: tuple[str, ...]) -> StepResult:
        if events[0] == "init":
            self._normalise()
        T, cov = self._estimate()
        ess = self.effective_sample_size()
        if self.config.resample == "always" or ess < 0.5 * self.config.particles:
            self._resample()
        return StepResult(T, cov, ess, events[-1], events)

    @staticmethod
    def _measurement(T_world_cam_meas: ArrayLike | None) -> tuple[Array | None, Array | None]:
        if T_world_cam_meas is None:
            return None, None
        T = check_shape(T_world_cam_meas, (4, 4), "T_world_cam_meas")
        if not np.all(np.isfinite(T[:3])):
            return None, None
        return T[:3, 3].copy(), quat.from_matrix(T[:3, :3])


@dataclass(frozen=True)
class FilteredSequence:
    """Output of :func:`filter_sequence`: estimates (N,4,4), covariances (N,6,6), ESS (N,), events (N,)."""

    T_world_cam: Array
    covariance: Array
    ess: Array
    events: list[str]

    def event_counts(self) -> dict[str, int]:
        parts = [e.split("+") for e in self.events]
        counts = {e: sum(e in p for p in parts) for e in EVENTS}
        return {e: n for e, n in counts.items() if n}


def sequence_inputs(stamps_ns: ArrayLike, T_world_cam_meas: ArrayLike, motions: ArrayLike | None
                    ) -> tuple[NDArray[np.int64], Array, Array | None]:
    """Checked (stamps (N,), measured poses (N,4,4), motions (N,4,4) or None) of a sequence."""
    T_meas = check_shape(T_world_cam_meas, (None, 4, 4), "T_world_cam_meas")
    stamps = np.asarray(stamps_ns)
    if stamps.shape != (len(T_meas),):
        raise FilterError(f"stamps_ns: expected shape ({len(T_meas)},), got {stamps.shape}")
    moves = None if motions is None else check_shape(motions, (len(T_meas), 4, 4), "motions")
    return stamps, T_meas, moves


def filter_sequence(stamps_ns: ArrayLike, T_world_cam_meas: ArrayLike, config: FilterConfig | None = None,
                    rng: RngLike = None, motions: ArrayLike | None = None) -> FilteredSequence:
    """Run the filter over measured poses (N,4,4) at increasing ``stamps_ns`` (N,); NaN rows predict only.
    ``motions`` (N,4,4): each frame's T_prev_cur from odometry, NaN where there is none."""
    stamps, T_meas, moves = sequence_inputs(stamps_ns, T_world_cam_meas, motions)
    pf = ParticleFilter(config, rng)
    out_T = np.empty_like(T_meas)
    out_cov = np.empty((len(T_meas), 6, 6))
    ess = np.empty(len(T_meas))
    events: list[str] = []
    for i, (stamp, T) in enumerate(zip(stamps, T_meas, strict=True)):
        result = pf.step(T, int(stamp), motion=None if moves is None else moves[i])
        out_T[i], out_cov[i], ess[i] = result.T_world_cam, result.covariance, result.ess
        events.append("+".join(result.events))
    return FilteredSequence(out_T, out_cov, ess, events)
