"""Orchestration of the calibration on an in-memory recording.

Target mode: still intervals -> board detection per pose (image hypotheses and cloud) -> coarse
6-DOF extrinsic -> fine edge alignment over all poses. Targetless mode: scan/image pairs ->
fine edge alignment from the initial extrinsic. Stage timings are logged and returned; poses are
processed with a progress bar.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from fusionloc.calib.coarse import CoarseConfig, CoarseResult, PoseObservation, estimate_coarse
from fusionloc.calib.detect_cloud import CloudDetectConfig, detect_board_cloud
from fusionloc.calib.detect_image import ImageDetectConfig, detect_board_image
from fusionloc.calib.edge_score import EdgeFrame, EdgeScorer, make_edge_frame
from fusionloc.calib.edges import DEFAULT_ALPHA, DEFAULT_GAMMA, edge_distance_image
from fusionloc.calib.fine import AXES, FineConfig, FineResult, refine
from fusionloc.calib.frames import LidarScan, Recording
from fusionloc.calib.lidar_edges import edge_boundary_points, intensity_edge_points
from fusionloc.calib.observability import Observability, ObservabilityConfig, check_observability
from fusionloc.calib.static_segments import StaticConfig, static_segments
from fusionloc.calib.target import DEFAULT_TARGET, TargetBoard
from fusionloc.calib.transforms import invert, transform_points, validate_transform
from fusionloc.errors import CalibrationError, InputError
from fusionloc.rng import RngLike, as_generator

log = logging.getLogger(__name__)

BOARD_MARGIN_M = 0.1  # LiDAR edge points this close to the board's plane and outline are the board's own


@dataclass(frozen=True)
class CalibConfig:
    """Every setting of one calibration run (saved with the result)."""

    target: TargetBoard = DEFAULT_TARGET
    static: StaticConfig = field(default_factory=StaticConfig)
    image: ImageDetectConfig = field(default_factory=ImageDetectConfig)
    cloud: CloudDetectConfig = field(default_factory=CloudDetectConfig)
    coarse: CoarseConfig = field(default_factory=CoarseConfig)
    fine: FineConfig = field(default_factory=FineConfig)
    observability: ObservabilityConfig = field(default_factory=ObservabilityConfig)
    edge_alpha: float = DEFAULT_ALPHA
    edge_gamma: float = DEFAULT_GAMMA
    min_edge_weight: float = 0.3
    intensity_edge_weight: float = 1.0
    min_intensity_step: float = 0.3
    compensate_slope: bool = True
    centre_distance: bool = True
    centre_window_px: int = 31
    fine_scans_per_pose: int = 3
    max_targetless_frames: int = 40
    max_pair_gap_s: float = 0.06
    board_edges_only: bool = False
    board_model_edges: bool = False
    board_model_weight: float = 3.0
    board_model_spacing_m: float = 0.005
    target_search_deg: float = 0.5
    target_search_cm: float = 2.0
    workers: int = 2

    def __post_init__(self) -> None:
        if not (self.board_model_weight > 0 and self.board_model_spacing_m > 0):
            raise InputError(f"calib config: expected board_model_weight > 0 and board_model_spacing_m > 0, got "
                             f"{self.board_model_weight} and {self.board_model_spacing_m}")

    def to_dict(self) -> dict[str, Any]:
        """Plain Python values (YAML-safe)."""
        return _plain(asdict(self))


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


@dataclass(frozen=True)
class EdgeView:
    """What the fine stage saw in one frame: its name, image and scan indices, and in target mode
    the board centre (LiDAR frame) and reach (with ``board_edges_only``: only LiDAR edges on and
    around the board count) and the board's pose ``T_lidar_board`` as the cloud detection fitted it
    (with ``board_model_edges``: the board's own ring edges are replaced by its outline)."""

    name: str
    image: int
    scans: tuple[int, ...]
    board_centre_lidar: tuple[float, float, float] | None = None
    board_reach_m: float = 0.0
    T_lidar_board: NDArray[np.float64] | None = None


@dataclass
class CalibrationRun:
    """Result of :func:`calibrate`: the extrinsic after each stage, the stage results and timings."""

    T_cam_lidar: NDArray[np.float64]
    fine: FineResult
    T_initial: NDArray[np.float64] | None = None
    coarse: CoarseResult | None = None
    views: list[EdgeView] = field(default_factory=list)
    rejected: dict[str, str] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    observability: Observability | None = None
    edge_points: dict[str, int] = field(default_factory=dict)

    @property
    def poorly_observed(self) -> list[str]:
        """Axes whose sigma is too large or that the observability check found unconstrained."""
        unconstrained = self.observability.unconstrained_axes if self.observability else ()
        named = set(self.fine.poorly_observed) | set(unconstrained)
        return [a for a in AXES if a in named]

    def frame_scores(self) -> dict[str, float]:
        return {v.name: float(s) for v, s in zip(self.views, self.fine.frame_scores, strict=True)}


class _Stage:
    """Context manager that logs and records a stage's wall time."""

    def __init__(self, timings: dict[str, float], name: str):
        self.timings, self.name = timings, name

    def __enter__(self) -> _Stage:
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.timings[self.name] = time.perf_counter() - self.start
        log.info("stage %s: %.2f s", self.name, self.timings[self.name])


def scan_edge_points(scan: LidarScan, config: CalibConfig
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64], int]:
    """The edge points (K,3) of one scan, their weights (K,) and how many of them, the last ones, are
    intensity steps: its ring edges (depth steps) above ``min_edge_weight`` and, when the scan has
    intensities and ``intensity_edge_weight`` > 0, its intensity steps with their weights scaled by it."""
    weights, points = edge_boundary_points(scan.points_lidar, scan.rings, compensate_slope=config.compensate_slope,
                                           origins=scan.origins_lidar)
    keep = weights > config.min_edge_weight
    points, weights = points[keep], weights[keep]
    if scan.intensity is None or config.intensity_edge_weight <= 0:
        return points, weights, 0
    steps, painted = intensity_edge_points(scan.points_lidar, scan.rings, scan.intensity,
                                           min_step=config.min_intensity_step, origins=scan.origins_lidar)
    return (np.concatenate([points, painted]), np.concatenate([weights, config.intensity_edge_weight * steps]),
            len(painted))


def _edge_frames(recording: Recording, views: list[EdgeView], config: CalibConfig,
                 progress: bool) -> tuple[list[EdgeFrame], dict[str, int]]:
    """The score's frames, and how many edge points of each kind their scans gave."""
    frames = []
    counts = {"depth_steps": 0, "intensity_steps": 0}
    for view in tqdm(views, desc="edge images", unit="frame", disable=not progress, leave=False):
        edges = [scan_edge_points(recording.scans[i], config) for i in view.scans]
        points = np.concatenate([p for p, _, _ in edges])
        weights = np.concatenate([w for _, w, _ in edges])
        from_intensity = sum(n for _, _, n in edges)
        counts["intensity_steps"] += from_intensity
        counts["depth_steps"] += len(points) - from_intensity
        if view.board_centre_lidar is not None:
            near = np.linalg.norm(points - np.asarray(view.board_centre_lidar), axis=1) < view.board_reach_m
            points, weights = points[near], weights[near]
        if view.T_lidar_board is not None:
            points, weights = with_board_outline(points, weights, view.T_lidar_board, config)
        D = edge_distance_image(recording.images[view.image].image_rgb, config.edge_alpha, config.edge_gamma)
        frames.append(make_edge_frame(points, weights, D, recording.camera, centre=config.centre_distance,
                                      centre_window_px=config.centre_window_px))
    return frames, counts


def with_board_outline(points_lidar: NDArray[np.float64], weights: NDArray[np.float64],
                        T_lidar_board: NDArray[np.float64], config: CalibConfig
                        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The scene's LiDAR edge points without the board's own, plus the board's outline and hole rims
    at its fitted pose, each with ``board_model_weight``. A ring edge says where the board ends only
    to within one azimuth step (0.2°: 1 cm at 3 m); the pose fitted to all the board's points and
    rims places the whole outline, the top and bottom sides included, to about a millimetre."""
    on_board = config.target.near_board(transform_points(invert(T_lidar_board), points_lidar), BOARD_MARGIN_M)
    outline = config.target.boundary_points_board(config.board_model_spacing_m)
    return (np.concatenate([points_lidar[~on_board], transform_points(T_lidar_board, outline)]),
            np.concatenate([weights[~on_board], np.full(len(outline), config.board_model_weight)]))


def _targetless_views(recording: Recording, config: CalibConfig) -> list[EdgeView]:
    """Each scan with its nearest image (within ``max_pair_gap_s``), evenly thinned to the maximum."""
    stamps = np.array([img.stamp_ns for img in recording.images], dtype=np.int64)
    views = []
    for k, scan in enumerate(recording.scans):
        j = int(np.argmin(np.abs(stamps - scan.stamp_ns)))
        if abs(int(stamps[j]) - scan.stamp_ns) <= config.max_pair_gap_s * 1e9:
            views.append(EdgeView(f"scan {k}", j, (k,)))
    if not views:
        raise CalibrationError(f"{recording.source}: no scan has an image within {config.max_pair_gap_s * 1e3:.0f} ms")
    if len(views) > config.max_targetless_frames:
        pick = np.linspace(0, len(views) - 1, config.max_targetless_frames).round().astype(int)
        views = [views[i] for i in pick]
    return views


def _detect_one(task: tuple[list[tuple[NDArray[np.float64], NDArray[np.int64]]], NDArray[np.uint8], Any,
                             CalibConfig, int]) -> tuple[Any, Any, str]:
    """Board detection of one pose (cloud, image hypotheses), or the reason it failed."""
    scans, image, camera, config, seed = task
    try:
        cloud = detect_board_cloud(scans, config.target, config.cloud, rng=seed)
        images = detect_board_image(image, camera, config.target, config.image)
    except CalibrationError as err:
        return None, None, str(err)
    return cloud, images, ""


def _detect_poses(recording: Recording, config: CalibConfig, progress: bool, rng: np.random.Generator,
                  timings: dict[str, float]) -> tuple[list[PoseObservation], list[EdgeView], dict[str, str]]:
    with _Stage(timings, "static segments"):
        segments = static_segments(recording.scans, recording.images, config.static)
    if not segments:
        raise CalibrationError(f"{recording.source}: no still interval of at least {config.static.min_scans} scans")
    log.info("%d still intervals", len(segments))
    observations, views, rejected = [], [], {}
    tasks = [([(s.points_lidar, s.rings) for s in recording.scans[seg.start:seg.stop]],
              recording.images[seg.image].image_rgb, recording.camera, config, int(rng.integers(0, 2**31 - 1)))
             for seg in segments]
    reach = 0.5 * float(np.hypot(config.target.width_m, config.target.height_m)) + 0.3
    with _Stage(timings, "board detection"):
        if config.workers > 1 and len(tasks) > 1:
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(max_workers=config.workers) as pool:
                results = list(tqdm(pool.map(_detect_one, tasks), total=len(tasks), desc="board poses",
                                    unit="pose", disable=not progress))
        else:
            results = [_detect_one(t) for t in tqdm(tasks, desc="board poses", unit="pose", disable=not progress)]
    for k, (seg, (cloud, images, reason)) in enumerate(zip(segments, results, strict=True)):
        name = f"pose {k} (scans {seg.start}-{seg.stop - 1})"
        if reason:
            rejected[name] = reason
            log.info("%s rejected: %s", name, reason)
            continue
        observations.append(PoseObservation(name, cloud, images))
        step = max(1, (seg.stop - seg.start) // config.fine_scans_per_pose)
        picked = tuple(range(seg.start, seg.stop, step))[: config.fine_scans_per_pose]
        cx, cy, cz = (float(v) for v in cloud.T_lidar_board[:3, 3])
        centre = (cx, cy, cz) if config.board_edges_only else None
        model = cloud.T_lidar_board if config.board_model_edges else None
        views.append(EdgeView(name, seg.image, picked, centre, reach, model))
    return observations, views, rejected


def calibrate(recording: Recording, config: CalibConfig | None = None, *, targetless: bool = False,
              T_init: NDArray[np.float64] | None = None, progress: bool = True, rng: RngLike = 0) -> CalibrationRun:
    """Estimate ``T_cam_lidar`` from ``recording`` (target sweep, or targetless from ``T_init``)."""
    cfg = config or CalibConfig()
    gen = as_generator(rng)
    recording.check()
    timings: dict[str, float] = {}
    start = time.perf_counter()
    T0 = T_init if T_init is not None else recording.T_cam_lidar_init
    coarse = None
    rejected: dict[str, str] = {}
    if targetless:
        if T0 is None:
            raise InputError(f"{recording.source}: targetless refinement needs an initial calibration (--init)")
        T_start = validate_transform(T0, "initial T_cam_lidar", tol=1e-4)
        views = _targetless_views(recording, cfg)
    else:
        observations, views, rejected = _detect_poses(recording, cfg, progress, gen, timings)
        if not observations and rejected:
            detail = "; ".join(f"{k}: {v}" for k, v in rejected.items())
            raise CalibrationError(f"no board found in any of {len(rejected)} still poses ({detail})")
        with _Stage(timings, "coarse"):
            coarse = estimate_coarse(observations, recording.camera, cfg.coarse, rejected)
        rejected = coarse.rejected
        used = set(coarse.used)
        views = [v for v in views if v.name in used]
        T_start = coarse.T_cam_lidar
        log.info("coarse: %d poses, Kabsch rms %.1f mm, reprojection rms %.2f px", len(coarse.used),
                 coarse.kabsch_rms_m * 1e3, coarse.reprojection_rms_px)
    with _Stage(timings, "edge images"):
        frames, edge_counts = _edge_frames(recording, views, cfg, progress)
    if cfg.intensity_edge_weight > 0 and edge_counts["intensity_steps"] == 0:
        log.info("%s: no intensity steps scored (%s)", recording.source,
                 "the scans have no intensity" if all(s.intensity is None for s in recording.scans)
                 else f"none above {cfg.min_intensity_step} of the 99th percentile")
    # after the target stage the start is close: one round in a small box
    fine_cfg = cfg.fine if targetless else replace(cfg.fine, search_deg=cfg.target_search_deg,
                                                      search_cm=cfg.target_search_cm, rounds=1, restarts=0,
                                                      near_restarts=0)
    scorer = EdgeScorer(frames, recording.camera)
    observability = check_observability(scorer, T_start, cfg.observability)
    for warning in observability.warnings:
        log.warning("observability: %s", warning)
    with _Stage(timings, "fine"):
        fine = refine(scorer, T_start, fine_cfg, rng=gen)
    timings["total"] = time.perf_counter() - start
    log.info("fine: score %.4g (start %.4g), %d evaluations of %d edge points", fine.score, fine.start_score,
             fine.evaluations, scorer.n_points)
    return CalibrationRun(fine.T_cam_lidar, fine, None if T0 is None else np.asarray(T0, dtype=np.float64),
                          coarse, views, rejected, timings, observability, edge_counts)
