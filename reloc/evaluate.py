"""Evaluate a sequence of regressed poses against ground truth, raw, through the particle filter (with
constant-velocity motion, and with the motion measured by LiDAR odometry) and with a LiDAR map."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusionloc.errors import FilterError
from fusionloc.reloc.consensus import ConsensusConfig, ConsensusSequence, consensus_sequence
from fusionloc.reloc.icp import IcpConfig, IcpRefiner
from fusionloc.reloc.map_likelihood import MapConfig, MapModel, deskew_camera_points
from fusionloc.reloc.metrics import check_poses, check_stamps, pose_errors, summarize
from fusionloc.reloc.particle_filter import (
    FilterConfig,
    FilteredSequence,
    ParticleFilter,
    Scan,
    StepResult,
    filter_sequence,
)
from fusionloc.rng import RngLike

Array = NDArray[np.float64]


@dataclass(frozen=True)
class MapRun:
    """The filter with the map (N frames): its output, the ICP-refined poses (N,4,4), which ICP results
    passed the gates (N,), and the settings."""

    filtered: FilteredSequence
    T_world_cam_icp: Array
    icp_accepted: NDArray[np.bool_]
    map_config: MapConfig
    icp_config: IcpConfig
    map_source: str = ""


@dataclass(frozen=True)
class Evaluation:
    """Poses (N,4,4) of one sequence, their per-frame errors and, with the filter, its output; with
    odometry (each frame's T_prev_cur (N,4,4), NaN where none) the filter's output driven by it and
    the odometry consensus of the poses (:mod:`fusionloc.reloc.consensus`), causal and offline."""

    stamps_ns: NDArray[np.int64]
    T_world_cam_gt: Array
    T_world_cam_raw: Array
    raw_translation_m: Array
    raw_rotation_deg: Array
    filtered: FilteredSequence | None = None
    pf_translation_m: Array | None = None
    pf_rotation_deg: Array | None = None
    pf_config: FilterConfig | None = None
    mapped: MapRun | None = None
    motions: Array | None = None
    odometry: FilteredSequence | None = None
    consensus: ConsensusSequence | None = None
    offline_consensus: ConsensusSequence | None = None

    def stage_errors(self) -> dict[str, tuple[Array, Array]]:
        """``{'odom': (translation m, rotation deg), 'cons': ..., 'offline': ..., 'map': ..., 'icp': ...}`` per
        frame: the filter with odometry and the odometry consensus, causal and offline (when they ran), and
        with the map (when it ran)."""
        stages = {}
        if self.odometry is not None:
            stages["odom"] = pose_errors(self.odometry.T_world_cam, self.T_world_cam_gt, "odometry-filtered poses",
                                         "ground-truth poses")
        if self.consensus is not None:
            stages["cons"] = pose_errors(self.consensus.T_world_cam, self.T_world_cam_gt, "consensus poses",
                                         "ground-truth poses")
        if self.offline_consensus is not None:
            stages["offline"] = pose_errors(self.offline_consensus.T_world_cam, self.T_world_cam_gt,
                                            "offline consensus poses", "ground-truth poses")
        if self.mapped is not None:
            stages["map"] = pose_errors(self.mapped.filtered.T_world_cam, self.T_world_cam_gt, "map-filtered poses",
                                        "ground-truth poses")
            stages["icp"] = pose_errors(self.mapped.T_world_cam_icp, self.T_world_cam_gt, "ICP poses",
                                        "ground-truth poses")
        return stages

    def metrics(self) -> dict[str, dict[str, float | int]]:
        """``{'raw': summary, 'pf': ..., 'odom': ..., 'map': ..., 'icp': ...}`` (``pf`` only with the filter,
        ``odom``, ``cons`` and ``offline`` only with odometry, ``map`` and ``icp`` only with the map); see
        :func:`summarize`."""
        out = {"raw": summarize(self.raw_translation_m, self.raw_rotation_deg)}
        if self.pf_translation_m is not None and self.pf_rotation_deg is not None:
            out["pf"] = summarize(self.pf_translation_m, self.pf_rotation_deg)
        for name, (trans, rot) in self.stage_errors().items():
            out[name] = summarize(trans, rot)
        return out

    def medians(self, name: str) -> tuple[float, float]:
        """(translation median (m), rotation median (deg)) of a section: 'raw', 'pf', 'odom', 'cons', 'offline',
        'map' or 'icp'."""
        section = self.metrics()[name]
        return float(section["translation_median_m"]), float(section["rotation_median_deg"])


def evaluate_sequence(stamps_ns: ArrayLike, T_world_cam_pred: ArrayLike, T_world_cam_gt: ArrayLike,
                      pf_config: FilterConfig | None = None, rng: RngLike = 0, pf: bool = False) -> Evaluation:
    """Errors of predictions (N,4,4) against ground truth (N,4,4) at ``stamps_ns`` (N,).

    With ``pf`` (or a ``pf_config``) the predictions are also smoothed by the particle filter.
    """
    stamps = check_stamps(stamps_ns, "stamps_ns")
    T_pred = check_poses(T_world_cam_pred, "predicted poses")
    T_gt = check_poses(T_world_cam_gt, "ground-truth poses")
    for name, T in (("predicted poses", T_pred), ("ground-truth poses", T_gt)):
        if len(T) != len(stamps):
            raise FilterError(f"{name}: {len(T)} poses for {len(stamps)} stamps")
    if not pf and pf_config is None:
        return evaluation_of(stamps, T_pred, T_gt)
    config = pf_config or FilterConfig()
    return evaluation_of(stamps, T_pred, T_gt, filter_sequence(stamps, T_pred, config, rng), config)


def evaluation_of(stamps_ns: NDArray[np.int64], T_world_cam_pred: Array, T_world_cam_gt: Array,
                  filtered: FilteredSequence | None = None, pf_config: FilterConfig | None = None) -> Evaluation:
    """Errors of predictions and of an already computed filter output against ground truth (N,4,4)."""
    raw_t, raw_r = pose_errors(T_world_cam_pred, T_world_cam_gt, "predicted poses", "ground-truth poses")
    if filtered is None:
        return Evaluation(stamps_ns, T_world_cam_gt, T_world_cam_pred, raw_t, raw_r)
    pf_t, pf_r = pose_errors(filtered.T_world_cam, T_world_cam_gt, "filtered poses", "ground-truth poses")
    return Evaluation(stamps_ns, T_world_cam_gt, T_world_cam_pred, raw_t, raw_r, filtered, pf_t, pf_r, pf_config)


def odometry_filter(ev: Evaluation, motions: Array, config: FilterConfig, rng: RngLike = 0,
                    consensus: ConsensusConfig | None = None, offline: ConsensusConfig | None = None) -> Evaluation:
    """``ev`` with its predictions also filtered with each frame's measured motion T_prev_cur (N,4,4), and
    their odometry consensus, causal (``consensus``) and offline (``offline``, both sides of each frame),
    within ``radius_sigmas`` of the filter's position sigma."""
    filtered = filter_sequence(ev.stamps_ns, ev.T_world_cam_raw, config, rng, motions)
    agreed = [consensus_sequence(ev.stamps_ns, ev.T_world_cam_raw, motions, c.radius_m(config.sigma_p), c)
              for c in (consensus or ConsensusConfig(), offline or ConsensusConfig.offline())]
    return replace(ev, motions=np.asarray(motions), odometry=filtered, consensus=agreed[0],
                   offline_consensus=agreed[1])


def map_step(pf: ParticleFilter, icp: IcpRefiner, T_world_cam_meas: Array | None, stamp_ns: int,
             scan: Scan | None, motion: Array | None = None) -> tuple[StepResult, Array, bool]:
    """One frame of the map stage: the filter's step with the scan (and the measured motion T_prev_cur,
    if any), then ICP from its estimate with the scan motion-compensated by the filter's velocity.
    Returns the step, the refined pose (the estimate where ICP did not run or its gates failed) and
    whether ICP was accepted; an accepted refinement also corrects the particles
    (:meth:`ParticleFilter.correct`)."""
    result = pf.step(T_world_cam_meas, stamp_ns, scan, motion)
    T = result.T_world_cam
    if scan is None or not np.all(np.isfinite(T)) or "offmap" in result.events:
        return result, T, False
    v, w = pf.mean_velocity()
    refined = icp.refine(T, deskew_camera_points(scan[0], scan[1], v, w, T[:3, :3]))
    if refined.accepted:
        pf.correct(T, refined.T_world_cam)
    return result, refined.T_world_cam, refined.accepted


def map_filter_sequence(stamps_ns: ArrayLike, T_world_cam_meas: ArrayLike, scans: Iterable[Scan | None],
                        config: FilterConfig, map_model: MapModel, icp: IcpRefiner, rng: RngLike = 0,
                        motions: Array | None = None) -> MapRun:
    """The filter with the map over measured poses (N,4,4) and each frame's scan (camera frame), then
    ICP from each estimate with the scan motion-compensated by the filter's velocity; ``motions``
    (N,4,4, NaN where none): each frame's T_prev_cur from odometry for the filter's prediction."""
    T_meas = check_poses(T_world_cam_meas, "predicted poses")
    stamps = check_stamps(stamps_ns, "stamps_ns")
    pf = ParticleFilter(config, rng, map_model)
    n = len(T_meas)
    out_T, out_icp = np.empty((n, 4, 4)), np.empty((n, 4, 4))
    out_cov, ess = np.empty((n, 6, 6)), np.empty(n)
    accepted = np.zeros(n, dtype=bool)
    events: list[str] = []
    frames = 0
    for i, scan in enumerate(scans):
        if i >= n:
            raise FilterError(f"scans: more scans than the {n} measured poses")
        motion = None if motions is None else motions[i]
        result, out_icp[i], accepted[i] = map_step(pf, icp, T_meas[i], int(stamps[i]), scan, motion)
        out_T[i], out_cov[i], ess[i] = result.T_world_cam, result.covariance, result.ess
        events.append("+".join(result.events))
        frames += 1
    if frames != n:
        raise FilterError(f"scans: {frames} scans for {n} measured poses")
    return MapRun(FilteredSequence(out_T, out_cov, ess, events), out_icp, accepted, map_model.config, icp.config)


OFFMAP_WARN_FRACTION = 0.05
INCONSISTENT_WARN_FRACTION = 0.1


def map_warning(run: MapRun) -> str | None:
    """A warning when frames had no scan point in the map's extent or the filter was lost often."""
    counts = run.filtered.event_counts()
    frames = len(run.filtered.events)
    parts = []
    if counts.get("offmap", 0) > OFFMAP_WARN_FRACTION * frames:
        parts.append(f"{counts['offmap']} of {frames} scans had no point inside the map's extent (weighed by "
                     "the CNN alone): is the map of this place and in this frame?")
    if counts.get("lost", 0) > INCONSISTENT_WARN_FRACTION * frames:
        parts.append(f"{counts['lost']} of {frames} scans fitted the map poorly at the estimate "
                     f"({counts.get('reseed', 0)} re-seeds from the CNN)")
    return "; ".join(parts) or None


MEDIAN_CHI3 = 1.5382  # median of the norm of a 3-D standard normal vector
GATE_SIGMAS = 4.0
# Floor of the matched quaternion-distance sigma (about 1.1 deg of rotation). A regressor whose
# orientation is much sharper than its position (0.05 deg vs metres) would otherwise give a
# likelihood narrower than the particles' orientation spread between updates: the weights collapse
# onto a few particles chosen for orientation alone (effective sample size ~2 % of 1000) and the
# position and velocity estimates lag.
MIN_SIGMA_ORIENTATION = 0.01


def noise_matched_config(base: FilterConfig, T_world_cam_pred: ArrayLike, T_world_cam_gt: ArrayLike) -> FilterConfig:
    """``base`` with measurement sigmas, gates and initial spread set from a regressor's errors on
    held-out frames (N,4,4).

    Robust per-axis scales: σ_p = median ‖Δt‖ / 1.5382 and σ_q = median ‖q̂ - q‖ / 1.5382 (the median
    of a 3-D Gaussian's norm is 1.5382 σ; ‖q̂ - q‖ = 2 sin(θ/4) on the nearer hemisphere, θ the
    rotation error), σ_q at least ``MIN_SIGMA_ORIENTATION``. The gates allow 4 σ of the innovation,
    whose scale is up to √2 σ while the particles are as uncertain as one measurement (right after
    initialisation). The particles start with the measurement's spread: σ_p in position, 2 σ_q rad
    per rotation axis. The position random walk is σ_p per √s: over one second the filter may move
    one measurement sigma beyond its constant-velocity prediction. Without it the particle cloud
    shrinks far below σ_p, a run of biased or outlying measurements leaves it a wrong velocity, and
    the estimate drifts away from later, good measurements (up to 1.9x the raw error on a synthetic
    drive with white noise and 5 % outliers; 0.5-0.6x with it).
    """
    trans_m, rot_deg = pose_errors(T_world_cam_pred, T_world_cam_gt, "held-out predictions", "held-out truth")
    chord = 2.0 * np.sin(np.radians(rot_deg) / 4.0)
    sigma_p = max(float(np.median(trans_m)) / MEDIAN_CHI3, 1e-3)
    sigma_q = max(float(np.median(chord)) / MEDIAN_CHI3, MIN_SIGMA_ORIENTATION)
    gate = GATE_SIGMAS * math.sqrt(2.0)
    gate_deg = math.degrees(4.0 * math.asin(min(1.0, gate * sigma_q / 2.0)))
    return replace(base, sigma_position_m=sigma_p, sigma_orientation=sigma_q, gate_position_m=gate * sigma_p,
                   gate_orientation_deg=max(gate_deg, 1e-3), init_position_m=sigma_p,
                   init_orientation_rad=2.0 * sigma_q, position_noise_m=sigma_p)




MEDIAN_ABS_NORMAL = 0.6745  # median of |x| for x ~ N(0, 1)


def map_seed_config(base: MapConfig, T_world_cam_pred: ArrayLike, T_world_cam_gt: ArrayLike) -> MapConfig:
    """``base`` with the spread of the particles drawn around a CNN pose set from the regressor's errors
    on held-out frames (N,4,4): per world axis sqrt(median(eₐ²)) / 0.6745, the σ of a zero-mean normal
    with that median |e|; a bias counts in full, since the draws must reach the true pose."""
    T_pred = check_poses(T_world_cam_pred, "held-out predictions")
    T_gt = check_poses(T_world_cam_gt, "held-out truth")
    err = T_pred[:, :3, 3] - T_gt[:, :3, 3]
    std = np.sqrt(np.median(err**2, axis=0)) / MEDIAN_ABS_NORMAL
    return replace(base, seed_position_std_m=(float(std[0]), float(std[1]), float(std[2])))


def filter_warning(filtered: FilteredSequence, config: FilterConfig) -> str | None:
    """A hint when many measurements were rejected as outliers or degenerate (sigma likely too small)."""
    counts = filtered.event_counts()
    rejected = counts.get("outlier", 0) + counts.get("degenerate", 0)
    frames = len(filtered.events)
    if frames == 0 or rejected <= INCONSISTENT_WARN_FRACTION * frames:
        return None
    return (f"{rejected} of {frames} measurements were inconsistent with the filter ({counts}); the measurement "
            f"sigma ({config.sigma_p:g} m, {config.sigma_q:g}) may be too small for this regressor: set it from "
            "held-out errors (eval-reloc --sigma-from SPLIT) or with --sigma-position/--sigma-orientation")
