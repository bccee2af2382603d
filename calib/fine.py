"""Fine stage: coarse-to-fine 6-DOF search of the edge-alignment score around a start extrinsic.

The extrinsic is searched as ``T = Exp(delta) @ T_start`` with ``delta`` = (rotation vector, translation)
in the camera frame, inside a box of +-``search_deg`` / +-``search_cm``. A joint grid over
the three rotations, then levels of cyclic grid scans along each axis that shrink the box
around the best point, then a local optimiser (Powell) finishes. While a round raises the score
by more than ``round_gain``, the search runs again in a box of the same size centred on its
result (at most ``rounds`` rounds): from a start far off along several axes at once, one round
can stop on a ridge of the score that the next one leaves. The uncertainty per axis is
the half-width of the score peak at which the score falls by ``uncertainty_drop`` (from the
curvature at the optimum), or the spread of re-optimised results over a bootstrap of frames.
Pure numpy/scipy; no I/O.
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize

from fusionloc.calib.edge_score import EdgeScorer
from fusionloc.calib.transforms import from_rotvec, validate_transform
from fusionloc.errors import CalibrationError, InputError
from fusionloc.rng import RngLike, as_generator

log = logging.getLogger(__name__)

# Radians / metres per search unit: the search runs in degrees and centimetres.
UNIT_SCALE = np.array([np.radians(1.0)] * 3 + [0.01] * 3)
AXES = ("rot_x_deg", "rot_y_deg", "rot_z_deg", "trans_x_cm", "trans_y_cm", "trans_z_cm")


@dataclass(frozen=True)
class FineConfig:
    """Search box (half-widths), grid, local optimiser and uncertainty settings."""

    search_deg: float = 2.0
    search_cm: float = 10.0
    grid_steps: int = 7
    joint_rotation_steps: int = 9
    levels: int = 4
    shrink: float = 0.35
    max_cycles: int = 4
    local_tol: float = 1e-4
    local_max_evals: int = 400
    rounds: int = 3
    round_gain: float = 1e-3
    curvature_step_deg: float = 0.05
    curvature_step_cm: float = 0.3
    uncertainty_drop: float = 0.01
    bootstrap: int = 0
    flat_tol: float = 1e-4
    poor_deg: float = 0.5
    poor_cm: float = 3.0

    def __post_init__(self) -> None:
        if self.rounds < 1:
            raise InputError(f"fine config rounds: expected >= 1, got {self.rounds}")
        for name in ("search_deg", "search_cm", "shrink", "curvature_step_deg", "curvature_step_cm",
                     "uncertainty_drop", "flat_tol", "poor_deg", "poor_cm"):
            if not getattr(self, name) > 0:
                raise InputError(f"fine config {name}: expected > 0, got {getattr(self, name)}")
        if self.grid_steps < 3 or self.levels < 1:
            raise InputError("fine config: expected grid_steps >= 3 and levels >= 1")


@dataclass(frozen=True)
class FineResult:
    """Refined ``T_cam_lidar``, its score (total and per frame), the start score, per-axis
    uncertainty (deg, cm; in the camera frame) and the axes whose uncertainty is too large."""

    T_cam_lidar: NDArray[np.float64]
    score: float
    frame_scores: NDArray[np.float64]
    start_score: float
    uncertainty: dict[str, float]
    poorly_observed: list[str] = field(default_factory=list)
    evaluations: int = 0
    seconds: float = 0.0


def apply_delta(T_start: NDArray[np.float64], delta_units: NDArray[np.float64]) -> NDArray[np.float64]:
    """``Exp(delta) @ T_start`` with delta (6,) in (deg, deg, deg, cm, cm, cm)."""
    d = np.asarray(delta_units, dtype=np.float64) * UNIT_SCALE
    return from_rotvec(d[:3], d[3:]) @ T_start


class _Objective:
    def __init__(self, scorer: EdgeScorer, T_start: NDArray[np.float64]):
        self.scorer = scorer
        self.T_start = T_start
        self.evaluations = 0

    def __call__(self, delta: NDArray[np.float64]) -> float:
        self.evaluations += 1
        return self.scorer.score(apply_delta(self.T_start, delta))


def _grid_search(objective: _Objective, config: FineConfig, half: NDArray[np.float64],
                 centre: NDArray[np.float64]) -> tuple[NDArray[np.float64], float, float]:
    """Cyclic per-axis grid scans with a shrinking box; returns (best delta, best score, the
    relative score variation seen on the first level, to detect a flat landscape)."""
    best = centre.copy()
    best_score = objective(best)
    seen = [best_score]
    if config.joint_rotation_steps >= 3:
        # a joint grid over the three rotations first: the peak is narrow in 6-D and axis scans
        # from a start rotated about several axes at once can miss it
        axes = [np.linspace(-half[i], half[i], config.joint_rotation_steps) for i in range(3)]
        for rx, ry, rz in itertools.product(*axes):
            trial = centre.copy()
            trial[:3] += (rx, ry, rz)
            value = objective(trial)
            seen.append(value)
            if value > best_score:
                best, best_score = trial, value
    width = half.copy()
    for level in range(config.levels):
        for _ in range(config.max_cycles):
            moved = False
            for axis in range(6):
                offsets = np.linspace(-width[axis], width[axis], config.grid_steps)
                for off in offsets:
                    if off == 0.0:
                        continue
                    trial = best.copy()
                    trial[axis] += off
                    if abs(trial[axis] - centre[axis]) > half[axis] + 1e-9:
                        continue
                    value = objective(trial)
                    if level == 0:
                        seen.append(value)
                    if value > best_score:
                        best, best_score, moved = trial, value, True
            if not moved:
                break
        width = width * config.shrink
    spread = (max(seen) - min(seen)) / max(max(abs(v) for v in seen), 1e-300)
    return best, best_score, spread


def _local(objective: _Objective, start: NDArray[np.float64], config: FineConfig,
           half: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    start = np.clip(start, -half, half)
    res = minimize(lambda d: -objective(d), start, method="Powell",
                   bounds=list(zip(-half, half, strict=True)),
                   options={"xtol": config.local_tol, "ftol": config.local_tol * 1e-2,
                            "maxfev": config.local_max_evals})
    x = np.asarray(res.x, dtype=np.float64)
    value = objective(x)
    start_value = objective(start)
    return (x, value) if value >= start_value else (start, start_value)


def _curvature_uncertainty(objective: _Objective, best: NDArray[np.float64], best_score: float,
                           config: FineConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per axis: the second difference of the score and the half-width (units) of the peak where
    the score falls by ``uncertainty_drop`` under the quadratic model (inf when not a peak)."""
    steps = np.array([config.curvature_step_deg] * 3 + [config.curvature_step_cm] * 3)
    curvature = np.zeros(6)
    for axis in range(6):
        e = np.zeros(6)
        e[axis] = steps[axis]
        plus, minus = objective(best + e), objective(best - e)
        curvature[axis] = (plus + minus - 2.0 * best_score) / steps[axis] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma = np.where(curvature < 0, np.sqrt(2.0 * config.uncertainty_drop * abs(best_score) / -curvature), np.inf)
    return curvature, sigma


def _bootstrap_uncertainty(scorer: EdgeScorer, T_best: NDArray[np.float64], config: FineConfig,
                           rng: RngLike) -> NDArray[np.float64]:
    """Standard deviation (units) of re-optimised deltas over frame resamples."""
    gen = as_generator(rng)
    n = len(scorer.frames)
    half = np.array([config.search_deg] * 3 + [config.search_cm] * 3) * config.shrink ** (config.levels - 1)
    deltas = []
    for _ in range(config.bootstrap):
        pick = gen.integers(0, n, n)
        sub = EdgeScorer([scorer.frames[i] for i in pick], scorer.camera)
        objective = _Objective(sub, T_best)
        x, _ = _local(objective, np.zeros(6), config, half)
        deltas.append(x)
    return np.std(np.array(deltas), axis=0, ddof=1)


def refine(scorer: EdgeScorer, T_start: ArrayLike, config: FineConfig | None = None, *,
           rng: RngLike = 0) -> FineResult:
    """Maximise the edge score around ``T_start`` (4,4) inside the configured box.

    Raises :class:`CalibrationError` when no edge point projects into any image or the score
    landscape is flat (no trustworthy optimum).
    """
    cfg = config or FineConfig()
    T0 = validate_transform(T_start, "T_start", tol=1e-4)
    t_start = time.perf_counter()
    objective = _Objective(scorer, T0)
    start_score = objective(np.zeros(6))
    if scorer.points_in_view(T0) == 0:
        raise CalibrationError("fine stage: no LiDAR edge point projects into the images at the start "
                               "extrinsic (check the initial calibration and the intrinsics)")
    half = np.array([cfg.search_deg] * 3 + [cfg.search_cm] * 3)
    round_score, evaluations = start_score, 0
    for round_index in range(cfg.rounds):
        best, best_score, spread = _grid_search(objective, cfg, half, np.zeros(6))
        if round_index == 0 and spread < cfg.flat_tol:
            raise CalibrationError(f"fine stage: the score landscape is flat (relative variation {spread:.1e} "
                                   f"over +-{cfg.search_deg} deg / +-{cfg.search_cm} cm): refusing to claim a result")
        best, best_score = _local(objective, best, cfg, half)
        T_best = apply_delta(objective.T_start, best)
        gained = best_score - round_score > cfg.round_gain * max(abs(round_score), 1e-300)
        round_score = best_score
        if not gained or round_index == cfg.rounds - 1:
            break
        evaluations += objective.evaluations
        objective = _Objective(scorer, T_best)
    curvature, sigma = _curvature_uncertainty(objective, best, best_score, cfg)
    if np.all(curvature >= 0):
        raise CalibrationError("fine stage: the score has no peak on any axis (flat landscape): "
                               "refusing to claim a result")
    if cfg.bootstrap >= 2 and len(scorer.frames) >= 2:
        sigma = _bootstrap_uncertainty(scorer, T_best, cfg, rng)
    limits = np.array([cfg.poor_deg] * 3 + [cfg.poor_cm] * 3)
    poorly = [AXES[i] for i in range(6) if not sigma[i] <= limits[i]]
    at_edge = [AXES[i] for i in range(6) if abs(best[i]) > 0.98 * half[i]]
    if at_edge:
        log.warning("fine stage: optimum on the search box boundary along %s; widen --search-deg/--search-cm",
                    ", ".join(at_edge))
    if poorly:
        log.warning("fine stage: poorly observed axes %s (uncertainty %s)", ", ".join(poorly),
                    ", ".join(f"{sigma[AXES.index(a)]:.3g}" for a in poorly))
    return FineResult(T_cam_lidar=T_best, score=best_score, frame_scores=scorer.frame_scores(T_best),
                      start_score=start_score, uncertainty={a: float(s) for a, s in zip(AXES, sigma, strict=True)},
                      poorly_observed=poorly, evaluations=evaluations + objective.evaluations,
                      seconds=time.perf_counter() - t_start)
