"""Fine stage: coarse-to-fine 6-DOF search of the edge-alignment score around a start extrinsic.

The extrinsic is searched as ``T = Exp(delta) @ T_start`` with ``delta`` = (rotation vector, translation)
in the camera frame, inside the absolute box +-``search_deg`` / +-``search_cm`` around the start.
A joint grid over the three rotations, then levels of cyclic grid scans along each axis that
shrink around the best point, then a local optimiser (Nelder-Mead) finishes, in pixel units: each
axis scaled by the change that moves an edge point by about one pixel (in degrees and centimetres
a degree moves the image tens of times more than a centimetre, and a search in those units stops
short along the valleys where a rotation and a translation trade off). While a round raises the
score by more than ``round_gain``, the search runs again centred on its result (at most
``rounds`` rounds), still inside the same absolute box: from a start far off along several axes
at once, one round can stop on a ridge of the score that the next one leaves. Then ``restarts``
more searches, each from a point drawn uniformly in the box, and ``near_restarts`` from points
drawn around the start's optimum (within ``near_scale`` of the box's half-widths: the next valley
is often a few centimetres away), each on at most ``restart_frames`` evenly spaced frames (a basin
is found on a few frames at a fraction of the cost); the best of them by the full score is
searched again on every frame, and the highest score wins. The
score has other local optima in the box, chiefly along the valleys where a rotation and a
translation move the image alike (pitch with a vertical shift, yaw with a lateral one), and a
search from a start beyond such a valley can end in it. An optimum on the box's bound is a
warning naming the axis.

Uncertainty per axis (docs/method.md), not limited by the search box::

    Cov = A^-1 B A^-1 + 2 k |S| A^-1,   A = -Hessian of S,   B = sum_b (g_b - g_mean)(g_b - g_mean)^T

The first term is the cluster-robust (sandwich) covariance of the M-estimator
``delta* = argmax sum_b s_b(delta)`` over clusters b of edge points (image tiles of each frame),
from the clusters' score gradients ``g_b`` at the optimum: how far the optimum would move were
the scene's edges drawn again. The second is the score's profile: the half-width, with the other
axes re-optimised, of the region where the score stays within ``k = uncertainty_drop`` of its
peak (the model error that does not average out over clusters). Derivatives are central
differences with steps of ``curvature_px`` pixels (rotation ``1/f``, translation ``z_median / f``
per pixel). Optionally (``bootstrap``) the spread of full re-searches over resampled frames in
the same absolute box; the larger is reported. An axis whose sigma exceeds ``poor_deg`` /
``poor_cm`` is poorly observed.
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
    """Search box (half-widths), grid, local optimiser and uncertainty settings.

    ``poor_deg`` / ``poor_cm``: an axis is poorly observed when its sigma exceeds these (by
    default a third of 1 deg / 5 cm, so that an error of that size is flagged at 3 sigma).
    ``tiles``: the clusters of the sandwich covariance are ``tiles`` x ``tiles`` image tiles per frame.
    """

    search_deg: float = 2.0
    search_cm: float = 10.0
    grid_steps: int = 7
    joint_rotation_steps: int = 9
    levels: int = 4
    shrink: float = 0.35
    max_cycles: int = 4
    local_tol_px: float = 0.01
    local_max_evals: int = 1500
    rounds: int = 3
    round_gain: float = 1e-3
    restarts: int = 5
    restart_frames: int = 20
    near_restarts: int = 5
    near_scale: float = 0.25
    tiles: int = 4
    curvature_px: float = 2.0
    uncertainty_drop: float = 0.05
    bootstrap: int = 0
    flat_tol: float = 1e-4
    poor_deg: float = 1.0 / 3.0
    poor_cm: float = 5.0 / 3.0

    def __post_init__(self) -> None:
        if self.rounds < 1:
            raise InputError(f"fine config rounds: expected >= 1, got {self.rounds}")
        if self.restarts < 0 or self.near_restarts < 0 or self.restart_frames < 1:
            raise InputError(f"fine config: expected restarts, near_restarts >= 0 and restart_frames >= 1, got "
                             f"{self.restarts}, {self.near_restarts} and {self.restart_frames}")
        for name in ("search_deg", "search_cm", "near_scale", "shrink", "curvature_px", "uncertainty_drop", "flat_tol",
                     "poor_deg", "poor_cm"):
            if not getattr(self, name) > 0:
                raise InputError(f"fine config {name}: expected > 0, got {getattr(self, name)}")
        if self.grid_steps < 3 or self.levels < 1 or self.tiles < 1:
            raise InputError("fine config: expected grid_steps >= 3, levels >= 1 and tiles >= 1")


@dataclass(frozen=True)
class FineResult:
    """Refined ``T_cam_lidar``, its score (total and per frame), the start score, per-axis
    uncertainty (1 sigma, deg and cm, in the camera frame; inf where the score has no peak), the
    axes whose uncertainty is too large, the axes whose optimum lies on the search box's bound, and
    the box's half-widths (deg, cm) around the start."""

    T_cam_lidar: NDArray[np.float64]
    score: float
    frame_scores: NDArray[np.float64]
    start_score: float
    uncertainty: dict[str, float]
    poorly_observed: list[str] = field(default_factory=list)
    at_bound: list[str] = field(default_factory=list)
    search_box: tuple[float, float] = (0.0, 0.0)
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
        self.pixel_step = pixel_steps(scorer, T_start)  # (deg, cm) per pixel: the local optimiser's units

    def __call__(self, delta: NDArray[np.float64]) -> float:
        self.evaluations += 1
        return self.scorer.score(apply_delta(self.T_start, delta))


def _grid_search(objective: _Objective, config: FineConfig, half: NDArray[np.float64],
                 centre: NDArray[np.float64]) -> tuple[NDArray[np.float64], float, float]:
    """Cyclic per-axis grid scans around ``centre`` with a shrinking width, inside the absolute
    box ``|delta| <= half``; returns (best delta, best score, the relative score variation seen
    on the first level, to detect a flat landscape)."""
    best = centre.copy()
    best_score = objective(best)
    seen = [best_score]

    def inside(trial: NDArray[np.float64]) -> bool:
        return bool(np.all(np.abs(trial) <= half + 1e-9))

    if config.joint_rotation_steps >= 3:
        # a joint grid over the three rotations first: the peak is narrow in 6-D and axis scans
        # from a start rotated about several axes at once can miss it
        axes = [np.linspace(-half[i], half[i], config.joint_rotation_steps) for i in range(3)]
        for rx, ry, rz in itertools.product(*axes):
            trial = centre.copy()
            trial[:3] += (rx, ry, rz)
            if not inside(trial):
                continue
            value = objective(trial)
            seen.append(value)
            if value > best_score:
                best, best_score = trial, value
    width = half.copy()
    for level in range(config.levels):
        for _ in range(config.max_cycles):
            moved = False
            for axis in range(6):
                for off in np.linspace(-width[axis], width[axis], config.grid_steps):
                    trial = best.copy()
                    trial[axis] += off
                    if off == 0.0 or not inside(trial):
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
    """Nelder-Mead from ``start`` in pixel units (``objective.pixel_step`` per unit), a first simplex
    of 2 px along each axis (towards the box's inside), inside the box; the start where it ends lower."""
    step = objective.pixel_step
    start = np.clip(start, -half, half)
    y0, y_half = start / step, half / step
    edge = np.where(y0 + 2.0 <= y_half, 2.0, -2.0)
    res = minimize(lambda y: -objective(y * step), y0, method="Nelder-Mead",
                   bounds=list(zip(-y_half, y_half, strict=True)),
                   options={"xatol": config.local_tol_px, "fatol": 1e-4, "maxfev": config.local_max_evals,
                            "initial_simplex": np.vstack([y0, y0 + np.diag(edge)])})
    x = np.clip(np.asarray(res.x, dtype=np.float64) * step, -half, half)
    value = objective(x)
    start_value = objective(start)
    return (x, value) if value >= start_value else (start, start_value)


def _search(objective: _Objective, config: FineConfig, half: NDArray[np.float64],
            centre: NDArray[np.float64] | None = None) -> tuple[NDArray[np.float64], float]:
    """Rounds of grid search and local optimisation from ``centre`` (default the start), each
    centred on the last result, all inside the absolute box ``|delta| <= half``; raises on a flat
    landscape."""
    best = np.zeros(6) if centre is None else np.asarray(centre, dtype=np.float64)
    round_score = objective(best)
    for round_index in range(config.rounds):
        best, best_score, spread = _grid_search(objective, config, half, best)
        if round_index == 0 and spread < config.flat_tol:
            raise CalibrationError(f"fine stage: the score landscape is flat (relative variation {spread:.1e} "
                                   f"over +-{config.search_deg} deg / +-{config.search_cm} cm): "
                                   "refusing to claim a result")
        best, best_score = _local(objective, best, config, half)
        gained = best_score - round_score > config.round_gain * max(abs(round_score), 1e-300)
        round_score = best_score
        if not gained:
            break
    return best, round_score


def _search_with_restarts(objective: _Objective, config: FineConfig, half: NDArray[np.float64],
                          rng: np.random.Generator) -> tuple[NDArray[np.float64], float]:
    """:func:`_search` from the start; then ``config.restarts`` searches on a few frames from points
    drawn uniformly in the box and ``config.near_restarts`` from points drawn within ``near_scale`` of
    the box around the start's optimum; the best of them (full score) searched again on every frame;
    the highest score."""
    best, best_score = _search(objective, config, half)
    if config.restarts + config.near_restarts == 0:
        return best, best_score
    scorer = objective.scorer
    pick = np.unique(np.linspace(0, len(scorer.frames) - 1, min(config.restart_frames, len(scorer.frames)))
                     .round().astype(int))
    few = objective if len(pick) == len(scorer.frames) else \
        _Objective(EdgeScorer([scorer.frames[i] for i in pick], scorer.camera), objective.T_start)
    found = [_search(few, config, half, rng.uniform(-half, half))[0] for _ in range(config.restarts)]
    near = config.near_scale * half  # around the start's optimum: the valleys beside it
    found += [_search(few, config, half, np.clip(best + rng.uniform(-near, near), -half, half))[0]
              for _ in range(config.near_restarts)]
    full = [objective(x) for x in found]
    k = int(np.argmax(full))
    if full[k] > best_score:
        x, value = _search(objective, config, half, found[k])
        if value > best_score:
            log.info("fine stage: a restart found a higher optimum (score %.6g against %.6g), %s from the start's",
                     value, best_score, _describe(x - best))
            best, best_score = x, value
    objective.evaluations += few.evaluations if few is not objective else 0
    return best, best_score


def _describe(delta: NDArray[np.float64]) -> str:
    """A search-space offset (deg, cm) in words."""
    return f"{np.linalg.norm(delta[:3]):.2f} deg / {np.linalg.norm(delta[3:]):.2f} cm"


def pixel_steps(scorer: EdgeScorer, T: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per axis (deg, cm), the change that moves an edge point by about one pixel: rotation
    ``1/f`` rad, translation ``z_median / f`` (median depth of the edge points in view)."""
    cam = scorer.camera
    f = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
    z = (scorer.points.astype(np.float64) @ T[2, :3] + T[2, 3])
    u, v = scorer.pixels(T)
    inside = (u >= 0) & (u <= cam.width - 1) & (v >= 0) & (v <= cam.height - 1)
    z_median = float(np.median(z[inside])) if inside.any() else 1.0
    return np.array([np.degrees(1.0 / f)] * 3 + [100.0 * z_median / f] * 3)


def score_covariance(scorer: EdgeScorer, T_best: NDArray[np.float64], config: FineConfig) -> NDArray[np.float64]:
    """Covariance (6,6) of the optimum ``T_best`` (4,4) in (deg, cm): the cluster-robust sandwich
    ``A^-1 B A^-1`` plus the profile term ``2 k |S| A^-1`` (see the module notes). Directions in
    which ``A`` is not positive definite (no peak), or fewer than 8 clusters, give inf."""
    cam = scorer.camera
    h = config.curvature_px * pixel_steps(scorer, T_best)
    u, v = scorer.pixels(T_best)
    inside = (u >= 0) & (u <= cam.width - 1) & (v >= 0) & (v <= cam.height - 1)
    frame_of = np.repeat(np.arange(len(scorer.frames)), np.diff(scorer.bounds))
    n_tiles = config.tiles
    tile = (np.minimum(v * n_tiles / cam.height, n_tiles - 1).astype(np.int64) * n_tiles
            + np.minimum(u * n_tiles / cam.width, n_tiles - 1).astype(np.int64))
    _, cluster = np.unique((frame_of * n_tiles * n_tiles + tile)[inside], return_inverse=True)
    n = int(cluster.max(initial=-1)) + 1
    if n < 8:
        return np.full((6, 6), np.inf)
    weights = scorer.weights[inside].astype(np.float64)

    def clusters(x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Per-cluster scores (n,) at delta = x * h, each point in its cluster at T_best."""
        contrib = scorer.samples(apply_delta(T_best, x * h))[inside].astype(np.float64) * weights
        return np.asarray(np.bincount(cluster, contrib, minlength=n), dtype=np.float64)

    eye = np.eye(6)
    s0 = float(clusters(np.zeros(6)).sum())
    plus = np.array([clusters(eye[i]) for i in range(6)])
    minus = np.array([clusters(-eye[i]) for i in range(6)])
    G = (plus - minus).T / 2.0  # (n, 6): d s_b / d x, central differences
    H = np.diag(plus.sum(axis=1) + minus.sum(axis=1) - 2.0 * s0)
    for i, j in itertools.combinations(range(6), 2):
        pp, pm, mp, mm = (clusters(a * eye[i] + b * eye[j]).sum() for a, b in ((1, 1), (1, -1), (-1, 1), (-1, -1)))
        H[i, j] = H[j, i] = (pp - pm - mp + mm) / 4.0
    lam, V = np.linalg.eigh(-H)  # A = -H, positive definite at a peak
    good = lam > 1e-9 * max(float(np.abs(lam).max()), 1e-300)
    A_inv = (V[:, good] / lam[good]) @ V[:, good].T
    Gc = G - G.mean(axis=0)
    B = Gc.T @ Gc * n / max(n - 6, 1)
    cov = A_inv @ B @ A_inv + 2.0 * config.uncertainty_drop * abs(s0) * A_inv
    cov = cov * np.outer(h, h)
    unbounded = (V[:, ~good] ** 2).sum(axis=1) > 0.01  # axes with weight in a direction with no peak
    cov[unbounded, :] = cov[:, unbounded] = np.inf
    return cov


def _bootstrap_uncertainty(scorer: EdgeScorer, T_start: NDArray[np.float64], config: FineConfig,
                           half: NDArray[np.float64], rng: RngLike) -> NDArray[np.float64]:
    """Standard deviation (units) of full re-searches in the same absolute box over frame resamples."""
    gen = as_generator(rng)
    n = len(scorer.frames)
    deltas = []
    for _ in range(config.bootstrap):
        pick = gen.integers(0, n, n)
        sub = EdgeScorer([scorer.frames[i] for i in pick], scorer.camera)
        try:
            x, _ = _search(_Objective(sub, T_start), config, half)
        except CalibrationError:  # a flat resample: that draw constrains nothing
            return np.full(6, np.inf)
        deltas.append(x)
    return np.std(np.array(deltas), axis=0, ddof=1)


def refine(scorer: EdgeScorer, T_start: ArrayLike, config: FineConfig | None = None, *,
           rng: RngLike = 0) -> FineResult:
    """Maximise the edge score around ``T_start`` (4,4) inside the configured absolute box.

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
    gen = as_generator(rng)
    best, best_score = _search_with_restarts(objective, cfg, half, gen)
    T_best = apply_delta(T0, best)
    sigma = np.sqrt(np.diag(score_covariance(scorer, T_best, cfg)))
    if cfg.bootstrap >= 2 and len(scorer.frames) >= 2:
        sigma = np.maximum(sigma, _bootstrap_uncertainty(scorer, T0, cfg, half, gen))
    limits = np.array([cfg.poor_deg] * 3 + [cfg.poor_cm] * 3)
    poorly = [AXES[i] for i in range(6) if not sigma[i] <= limits[i]]
    at_bound = [AXES[i] for i in range(6) if abs(best[i]) > 0.98 * half[i]]
    if at_bound:
        log.warning("fine stage: optimum on the search box's bound along %s (+-%g deg / +-%g cm around the start); "
                    "the start is farther off than the box or the axis is unconstrained",
                    ", ".join(at_bound), cfg.search_deg, cfg.search_cm)
    if poorly:
        log.warning("fine stage: poorly observed axes %s (1 sigma %s)", ", ".join(poorly),
                    ", ".join(f"{sigma[AXES.index(a)]:.3g}" for a in poorly))
    return FineResult(T_cam_lidar=T_best, score=best_score, frame_scores=scorer.frame_scores(T_best),
                      start_score=start_score, uncertainty={a: float(s) for a, s in zip(AXES, sigma, strict=True)},
                      poorly_observed=poorly, at_bound=at_bound, search_box=(cfg.search_deg, cfg.search_cm),
                      evaluations=objective.evaluations,
                      seconds=time.perf_counter() - t_start)
