"""Odometry consensus: the CNN poses of the last few seconds, carried to the current frame by the LiDAR
odometry, and the largest set of them that agree, averaged.

In a season other than the training one the CNN is often wrong for tens of frames in a row (a
look-alike stretch of the avenue, a flipped heading). A recursive filter that trusts its motion
then follows such a run, or ignores the good poses after it. The consensus instead looks at a
window of past measurements at every frame. With the odometry's chain A_i (camera pose of frame i
in the odometry's own frame, A_i = A_{i-1} · T_prev_cur), the measurement Z_i of frame i predicts
the current frame t at

    C_i = Z_i · A_i⁻¹ · A_t

(world-from-camera, 4x4). The largest set of C_i that lie within ``radius_m`` of one C_j and within
``gate_orientation_deg`` of its orientation (ties: the latest j) gives the estimate's position in the
world's x and y: the set's mean. Its height (world z, up) and orientation are those of the
measurement nearest in time whose orientation lies within the gate of the set's member nearest in
time, in the set or not: a CNN pose off by metres in position usually still has the right
orientation, and a nearer measurement is carried less. Scan-to-scan odometry drifts in pitch
(about 0.15° per metre on the simulated drives, docs/method.md), which tilts a pose carried over
tens of metres by degrees and moves its height by metres. A run of wrong poses shorter than the
good ones in the window is outvoted, whatever its length before the window's start. The support
(the set's size) says how many measurements agree. A refused registration (NaN motion) breaks the
chain: the window starts again at that frame.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.distance import cdist

from fusionloc.calib.transforms import check_shape
from fusionloc.config import config_to_dict
from fusionloc.errors import FilterError
from fusionloc.reloc import quaternion as quat
from fusionloc.reloc.particle_filter import sequence_inputs

Array = NDArray[np.float64]


@dataclass(frozen=True)
class ConsensusConfig:
    """Window length (s of stamps before the frame), the agreement radius in units of the CNN's position
    sigma (σ_p of ``eval-reloc --sigma-from``), the orientation gate (deg) and the seconds after the
    frame also in the window (0: causal, as a robot runs it; > 0: offline, over a whole recording)."""

    window_s: float = 12.0
    radius_sigmas: float = 2.0
    gate_orientation_deg: float = 30.0
    future_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("window_s", "radius_sigmas", "gate_orientation_deg"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise FilterError(f"consensus {name}: expected a finite value > 0, got {value}")
        if not (self.future_s >= 0 and math.isfinite(self.future_s)):
            raise FilterError(f"consensus future_s: expected a finite value >= 0, got {self.future_s}")

    @classmethod
    def offline(cls, window_s: float = 24.0) -> ConsensusConfig:
        """The offline consensus: ``window_s`` seconds before and after each frame (24 s chosen on the
        simulated campus of world 7, docs/benchmarks.md "Offline consensus")."""
        return cls(window_s=window_s, future_s=window_s)

    def radius_m(self, sigma_position_m: float) -> float:
        """The agreement radius (m) for a CNN whose position sigma is ``sigma_position_m``."""
        return self.radius_sigmas * sigma_position_m

    def to_dict(self) -> dict[str, object]:
        return config_to_dict(self)


@dataclass(frozen=True)
class ConsensusSequence:
    """Output of :func:`consensus_sequence`: estimates (N,4,4), NaN before the first measurement, each
    frame's support (N,): how many measurements of the window agreed, the agreement radius (m) and the
    settings."""

    T_world_cam: Array
    support: NDArray[np.int64]
    radius_m: float
    config: ConsensusConfig


class OdometryConsensus:
    """Streaming consensus: call :meth:`step` with each frame's measured pose (or None), stamp and motion."""

    def __init__(self, radius_m: float, config: ConsensusConfig | None = None) -> None:
        if not (radius_m > 0 and math.isfinite(radius_m)):
            raise FilterError(f"consensus radius_m: expected a finite value > 0, got {radius_m}")
        self.config = config or ConsensusConfig()
        self.radius_m = float(radius_m)
        self._gate_dot = quat.min_abs_dot(self.config.gate_orientation_deg)
        # the window: (stamp_ns, G_i = Z_i · A_i⁻¹, G_i's quaternion), each measurement moved into the
        # odometry's frame
        self._window: deque[tuple[int, Array, Array]] = deque()
        self._A = np.eye(4)  # the current frame's pose in the odometry's frame
        self._last_stamp_ns: int | None = None

    def step(self, T_world_cam_meas: ArrayLike | None, stamp_ns: int,
             motion: ArrayLike | None = None) -> tuple[Array, int]:
        """Advance to ``stamp_ns`` by ``motion`` (T_prev_cur, 4x4; None or NaN breaks the chain) and add the
        measurement (4x4; None or NaN adds none). Returns the estimate (4,4; NaN while the window holds
        no measurement) and its support."""
        stamp_ns = int(stamp_ns)
        if self._last_stamp_ns is not None:
            if stamp_ns <= self._last_stamp_ns:
                raise FilterError(f"stamp_ns: stamps must increase, got {stamp_ns} after {self._last_stamp_ns}")
            T_prev_cur = None if motion is None else check_shape(motion, (4, 4), "motion")
            if T_prev_cur is not None and np.all(np.isfinite(T_prev_cur)):
                self._A = self._A @ T_prev_cur
            else:
                self._window.clear()
                self._A = np.eye(4)
        self._last_stamp_ns = stamp_ns
        if T_world_cam_meas is not None:
            Z = check_shape(T_world_cam_meas, (4, 4), "T_world_cam_meas")
            if np.all(np.isfinite(Z[:3])):
                G = Z @ np.linalg.inv(self._A)
                self._window.append((stamp_ns, G, quat.from_matrix(G[:3, :3])))
        horizon = stamp_ns - int(round(self.config.window_s * 1e9))
        while self._window and self._window[0][0] <= horizon:
            self._window.popleft()
        if not self._window:
            return np.full((4, 4), np.nan), 0
        G = np.array([G for _, G, _ in self._window])
        q_G = np.array([q for _, _, q in self._window])
        return agreeing_estimate(G, q_G, self._A, np.arange(len(G))[::-1], self.radius_m, self._gate_dot)


def agreeing_estimate(G: Array, q_G: Array, A_t: Array, carried: ArrayLike, radius_m: float,
                      gate_dot: float) -> tuple[Array, int]:
    """The largest agreeing set among the carried poses C_i = G_i · A_t (G: K,4,4 with quaternions q_G: K,4;
    A_t: 4,4), each carried over ``carried`` (K,) frames: its mean horizontal position; height and
    orientation of the pose carried the least among those within the gate of the set's member carried
    the least. Ties between sets: the one around the pose carried the least. Two carried poses differ in
    orientation by R_Gi · R_Gj⁻¹ whatever A_t, so the gate compares q_G."""
    carried = np.asarray(carried)
    p = G[:, :3, :3] @ A_t[:3, 3] + G[:, :3, 3]
    d2 = cdist(p, p, "sqeuclidean")
    aligned = np.abs(q_G @ q_G.T) >= gate_dot
    agree = (d2 <= radius_m**2) & aligned
    counts = agree.sum(axis=1)
    best = np.flatnonzero(counts == counts.max())
    j = int(best[np.argmin(carried[best])])
    members = np.flatnonzero(agree[j])
    nearest_member = int(members[np.argmin(carried[members])])
    oriented = np.flatnonzero(aligned[nearest_member])  # holds that member itself
    T = G[oriented[np.argmin(carried[oriented])]] @ A_t
    T[:2, 3] = p[members, :2].mean(axis=0)
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T, int(counts[j])


def consensus_sequence(stamps_ns: ArrayLike, T_world_cam_meas: ArrayLike, motions: ArrayLike, radius_m: float,
                       config: ConsensusConfig | None = None) -> ConsensusSequence:
    """The consensus over measured poses (N,4,4; NaN rows: none) at increasing ``stamps_ns`` (N,) with
    each frame's odometry T_prev_cur (N,4,4; NaN where refused and for the first frame). With
    ``config.future_s`` > 0 the window also holds the measurements of the next ``future_s`` seconds
    (offline: every frame's estimate waits for them)."""
    stamps, T_meas, moves = sequence_inputs(stamps_ns, T_world_cam_meas, motions)
    assert moves is not None  # motions were given
    cons = OdometryConsensus(radius_m, config)
    if cons.config.future_s > 0:
        return _two_sided(stamps, T_meas, moves, cons)
    out = np.empty_like(T_meas)
    support = np.zeros(len(T_meas), dtype=np.int64)
    for i, (stamp, Z, motion) in enumerate(zip(stamps, T_meas, moves, strict=True)):
        out[i], support[i] = cons.step(Z, int(stamp), motion)
    return ConsensusSequence(out, support, cons.radius_m, cons.config)


def _two_sided(stamps_ns: NDArray[np.int64], T_meas: Array, motions: Array,
               cons: OdometryConsensus) -> ConsensusSequence:
    """The consensus at frame t over the measurements i of (t − window_s, t + future_s] on t's unbroken odometry
    chain, each carried by C_i = Z_i · A_i⁻¹ · A_t."""
    n = len(T_meas)
    A = np.empty((n, 4, 4))  # each frame's pose in the odometry's frame of its chain
    chain = np.zeros(n, dtype=np.int64)
    for i in range(n):
        linked = i > 0 and bool(np.all(np.isfinite(motions[i])))
        A[i] = A[i - 1] @ motions[i] if linked else np.eye(4)
        chain[i] = chain[i - 1] + (not linked) if i > 0 else 0
    measured = np.all(np.isfinite(T_meas[:, :3]), axis=(1, 2))
    G = np.full_like(T_meas, np.nan)
    G[measured] = T_meas[measured] @ np.linalg.inv(A[measured])
    q_G = np.full((n, 4), np.nan)
    q_G[measured] = [quat.from_matrix(R) for R in G[measured, :3, :3]]
    gate_dot = quat.min_abs_dot(cons.config.gate_orientation_deg)
    past_ns = int(round(cons.config.window_s * 1e9))
    future_ns = int(round(cons.config.future_s * 1e9))
    out = np.full_like(T_meas, np.nan)
    support = np.zeros(n, dtype=np.int64)
    for t in range(n):
        offset = stamps_ns - stamps_ns[t]
        members = np.flatnonzero(measured & (chain == chain[t]) & (offset > -past_ns) & (offset <= future_ns))
        if len(members):
            out[t], support[t] = agreeing_estimate(G[members], q_G[members], A[t], np.abs(members - t),
                                                   cons.radius_m, gate_dot)
    return ConsensusSequence(out, support, cons.radius_m, cons.config)
