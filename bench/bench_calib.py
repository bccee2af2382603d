"""LiDAR-camera calibration: accuracy on simulated sweeps and on KITTI, run time, edge-image and score speed.

Accuracy rows are distributions over cases (median, 90th percentile, worst), each with the share
of per-axis errors within 3 sigma of the reported uncertainty and the number of runs whose error
exceeds 1 deg or 5 cm without a flag (a poorly observed axis, an axis on the search bound, or a
refusal). Tuning and reporting sets are kept apart (see docs/benchmarks.md):

- ``calib-sim-*``: in-memory sweeps of the rig simulator (12 board poses, random extrinsics
  within 10 deg / 20 cm of the default rig, seeds 0-9), coarse stage and final result against
  the truth.
- ``calib-kitti-tune-*``: targetless refinement on KITTI training frames 1-5 (the frames the
  method was developed on) from KITTI's calibration and from starts perturbed by 1-2 deg /
  5-10 cm, against KITTI's own calibration.
- ``calib-kitti-report-*``: the same on frames no setting was chosen on: ``extra/000114`` +
  ``extra/002155`` (same calibration day), the single ``raw-format`` frame (whose runs must
  be refused: one frame cannot constrain the extrinsic), and the other calibration day's two
  frames, ``training/000000`` + ``extra/007347``, calibrated together.
- ``calib-sweep-20-poses-s``: the whole coarse-to-fine run on a 20-pose sweep.
- ``edge-image-ms-1280x720``: Sobel edges and the exact inverse distance transform of one
  1280x720 image, against OpenCV's own chessboard distance transform of the thresholded edges
  (``cv2.distanceTransform`` with ``DIST_C``, then ``gamma^d``: the binary approximation).
- ``edge-score-Mpts-per-s``: edge-score point projections per second, against a plain
  reference (the camera model's float64 projection and SciPy's bilinear ``map_coordinates``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from fusionloc.bench.common import BenchRow, check, median_seconds
from fusionloc.calib.fine import AXES
from fusionloc.calib.frames import Recording
from fusionloc.calib.pipeline import CalibrationRun
from fusionloc.calib.transforms import perturb, to_rotvec, transform_error
from fusionloc.errors import DatasetError, FusionlocError


def sim_sweep(poses: int, extrinsic_seed: int) -> tuple[Recording, np.ndarray]:
    """A 1280x720 sweep with 4 scans per pose rendered in memory (as ``sim-rig calib-sweep``)."""
    from fusionloc.sim.sweep import simulated_sweep

    sweep = simulated_sweep(poses, extrinsic_seed, resolution=(1280, 720), scans_per_pose=4,
                            seed=extrinsic_seed + 1000)
    return sweep.recording, sweep.T_cam_lidar


@dataclass
class CalibCase:
    """One calibration run against its truth: per-axis error and 1-sigma (deg, cm), whether it
    was flagged (poorly observed axis, optimum on the search bound, or refused)."""

    error: NDArray[np.float64]
    sigma: NDArray[np.float64]
    flagged: bool
    refused: bool = False


def calib_case(run: CalibrationRun | None, T_true: NDArray[np.float64]) -> CalibCase:
    if run is None:
        return CalibCase(np.full(6, np.nan), np.full(6, np.nan), True, True)
    rotvec, t = to_rotvec(T_true @ np.linalg.inv(run.T_cam_lidar))  # T_true = Exp(e) T_est
    sigma = np.array([run.fine.uncertainty[a] for a in AXES])
    return CalibCase(np.concatenate([np.degrees(rotvec), t * 100]), sigma,
                 bool(run.poorly_observed or run.fine.at_bound))


def accuracy_rows(prefix: str, cases: list[CalibCase], rot_median: float | None, cm_median: float | None
                   ) -> list[BenchRow]:
    """Median / 90th percentile / worst rotation and translation error, 3-sigma coverage and the
    unflagged large errors over ``cases`` (refused runs count only in the last row)."""
    done = [c for c in cases if not c.refused]
    rows = []
    if done:
        e = np.array([c.error for c in done])
        rot = np.degrees(np.array([np.linalg.norm(np.radians(x[:3])) for x in e]))
        cm = np.linalg.norm(e[:, 3:], axis=1)
        for what, values, unit, target in (("rot-deg", rot, "deg", rot_median), ("trans-cm", cm, "cm", cm_median)):
            for stat, value in (("median", np.median(values)), ("p90", np.quantile(values, 0.9)),
                                ("worst", np.max(values))):
                goal = target if stat == "median" else None
                rows.append(BenchRow(f"{prefix}-{what}-{stat}", float(value), None, unit, None,
                                     f"<= {goal}" if goal is not None else "",
                                     check(float(value), "<=", goal) if goal is not None else None))
        z = np.abs(e) / np.array([c.sigma for c in done])
        coverage = float(np.mean(z <= 3.0))
        rows.append(BenchRow(f"{prefix}-sigma-coverage-3", coverage, None, "share of axes", None, ">= 0.9",
                             check(coverage, ">=", 0.9)))
    silent = sum(1 for c in done if not c.flagged
                 and (np.linalg.norm(np.radians(c.error[:3])) > np.radians(1.0) or np.linalg.norm(c.error[3:]) > 5.0))
    rows.append(BenchRow(f"{prefix}-unflagged-large-errors", float(silent), None,
                         f"runs of {len(cases)} ({len(cases) - len(done)} refused)", None, "<= 0",
                         check(float(silent), "<=", 0.0)))
    return rows


def _sim_rows(quick: bool) -> list[BenchRow]:
    from fusionloc.calib.pipeline import calibrate

    seeds = range(3) if quick else range(10)
    coarse, final = [], []
    for seed in seeds:
        recording, truth = sim_sweep(12, seed)
        try:
            run = calibrate(recording, progress=False, rng=seed)
        except FusionlocError as err:  # a refused sweep counts as flagged, reported below
            logging.getLogger(__name__).warning("sim sweep %d failed: %s", seed, err)
            final.append(calib_case(None, truth))
            continue
        final.append(calib_case(run, truth))
        if run.coarse is not None:
            coarse.append(transform_error(run.coarse.T_cam_lidar, truth))
    rows = accuracy_rows("calib-sim", final, 0.03, 0.3)
    c = np.array(coarse).reshape(-1, 2)
    rot, cm = float(np.median(c[:, 0])), float(np.median(c[:, 1]) * 100)
    rows.append(BenchRow("calib-sim-coarse-rot-deg-median", rot, None, "deg", None, "<= 1.0", check(rot, "<=", 1.0)))
    rows.append(BenchRow("calib-sim-coarse-trans-cm-median", cm, None, "cm", None, "<= 3.0", check(cm, "<=", 3.0)))
    return rows


def starts_around(T: NDArray[np.float64], starts: int, rng: np.random.Generator) -> list[NDArray[np.float64]]:
    """``T`` itself, then ``starts`` starts perturbed by 1-2 deg and 5-10 cm in random directions (the
    first draw, made for ``T`` too, keeps the documented KITTI starts)."""
    out = []
    for k in range(starts + 1):
        axis, shift = rng.normal(size=3), rng.normal(size=3)
        rot = axis / np.linalg.norm(axis) * np.radians(2.0) * rng.uniform(0.5, 1.0)
        trans = shift / np.linalg.norm(shift) * 0.10 * rng.uniform(0.5, 1.0)
        out.append(T if k == 0 else perturb(T, rot, trans))
    return out


def targetless_cases(recording: Recording, truth: NDArray[np.float64], starts: list[NDArray[np.float64]],
                     name: str) -> tuple[list[CalibCase], float]:
    """Targetless runs on ``recording`` from each start against ``truth``, and how far the run from
    the first start (the truth itself) moved, cm."""
    from fusionloc.calib.pipeline import calibrate

    cases, moved_cm = [], float("nan")
    for k, start in enumerate(starts):
        try:
            run = calibrate(recording, targetless=True, T_init=start, progress=False)
        except FusionlocError as err:
            logging.getLogger(__name__).warning("%s: refused: %s", name, err)
            cases.append(calib_case(None, truth))
            continue
        if k == 0:
            moved_cm = float(np.linalg.norm(run.T_cam_lidar[:3, 3] - truth[:3, 3]) * 100)
        cases.append(calib_case(run, truth))
    return cases, moved_cm


def targetless_rows(prefix: str, results: list[tuple[list[CalibCase], float]], medians: tuple[float, float],
                    moved_name: str, moved_limit_cm: float) -> list[BenchRow]:
    """:func:`accuracy_rows` over the cases of several :func:`targetless_cases` results (rotation
    and translation median targets ``medians``), and the worst move from the truth."""
    cases = [c for run_cases, _ in results for c in run_cases]
    moved = [m for _, m in results]
    worst = float(np.nanmax(moved)) if np.isfinite(moved).any() else float("nan")
    return [*accuracy_rows(prefix, cases, *medians),
            BenchRow(f"{prefix}-{moved_name}", worst, None, "cm", None, f"<= {moved_limit_cm:g}",
                     check(worst, "<=", moved_limit_cm))]


def _kitti_cases(folder: Path, frames: tuple[int, int], starts: int) -> tuple[list[CalibCase], float]:
    """Targetless runs on ``folder``'s frames: from KITTI's calibration (returns how far it moved, cm)
    and from ``starts`` starts perturbed by 1-2 deg / 5-10 cm, against KITTI's calibration."""
    from fusionloc.dataset.recording import InputOptions, load_recording

    recording = load_recording(folder, InputOptions(kitti_frames=frames), progress=False)
    T_kitti = recording.T_cam_lidar_init
    if T_kitti is None:
        raise DatasetError(f"{folder}: no KITTI calibration")
    return targetless_cases(recording, T_kitti, starts_around(T_kitti, starts, np.random.default_rng(7)), str(folder))


def kitti_group(root: Path, members: list[tuple[str, str]], out: Path) -> Path:
    """A KITTI-layout folder ``out`` of links to the frames ``members`` ((subfolder, frame stem), all
    of one calibration group) of ``root``: frames kept in different folders calibrated together."""
    for sub, suffix in (("velodyne", ".bin"), ("image_2", ".png"), ("calib", ".txt")):
        (out / sub).mkdir(parents=True, exist_ok=True)
        for folder, stem in members:
            (out / sub / f"{stem}{suffix}").symlink_to(root / folder / sub / f"{stem}{suffix}")
    return out


def _kitti_rows(quick: bool) -> list[BenchRow]:
    import tempfile

    root = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti"
    if not root.is_dir():
        return [BenchRow("calib-kitti-report-rot-deg-median", float("nan"), None, "deg (no data)", None, "<= 0.2")]
    starts = 3 if quick else 8
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        # the other calibration day: training frame 0 and extra/007347
        day2 = kitti_group(root, [("training", "000000"), ("extra", "007347")], Path(tmp) / "day2")
        for name, parts in (("tune", [(root / "training", (1, 5))]),
                            ("report", [(root / "extra", (114, 2155)), (root / "raw-format", (0, 0)),
                                        (day2, (0, 7347))])):
            results = [_kitti_cases(folder, frames, starts) for folder, frames in parts if folder.is_dir()]
            rows += targetless_rows(f"calib-kitti-{name}", results, (0.2, 3.0), "from-kitti-moves-cm", 2.0)
    return rows


def _sweep_time_row() -> BenchRow:
    from fusionloc.calib.pipeline import calibrate

    recording, _ = sim_sweep(20, 11)
    start = time.perf_counter()
    calibrate(recording, progress=False)
    seconds = time.perf_counter() - start
    return BenchRow("calib-sweep-20-poses-s", seconds, None, "s", None, "<= 20", check(seconds, "<=", 20.0))


def _edge_image_row(quick: bool) -> BenchRow:
    import cv2

    from fusionloc.calib.edges import DEFAULT_ALPHA, DEFAULT_GAMMA, edge_distance_image, sobel_edges

    rng = np.random.default_rng(0)
    image = np.full((720, 1280, 3), 90, np.uint8)
    for _ in range(300):  # a scene of overlapping boxes: edges of every length and orientation
        x, y = int(rng.integers(0, 1280)), int(rng.integers(0, 720))
        w, h = (int(v) for v in rng.integers(5, 200, 2))
        cv2.rectangle(image, (x, y), (x + w, y + h), tuple(int(v) for v in rng.integers(0, 256, 3)), -1)
    repeats = 9 if quick else 31
    ours_s = median_seconds(lambda: edge_distance_image(image), repeats=repeats)

    def reference() -> np.ndarray:
        E = sobel_edges(image)
        d = cv2.distanceTransform((E < 0.1).astype(np.uint8), cv2.DIST_C, 3)
        return DEFAULT_ALPHA * E + (1 - DEFAULT_ALPHA) * np.power(np.float32(DEFAULT_GAMMA), d)

    ref_s = median_seconds(reference, repeats=repeats)
    ms = ours_s * 1e3
    return BenchRow("edge-image-ms-1280x720", ms, ref_s * 1e3, "ms", ref_s / ours_s, "<= 20", check(ms, "<=", 20.0))


def _score_speed_row(quick: bool) -> BenchRow:
    from scipy.ndimage import map_coordinates

    from fusionloc.calib.camera import pinhole
    from fusionloc.calib.edge_score import EdgeScorer, make_edge_frame
    from fusionloc.calib.transforms import from_rotvec, transform_points

    rng = np.random.default_rng(0)
    camera = pinhole(1242, 375, 721.5, 721.5, 609.6, 172.9, (-0.1, 0.02, 0.0, 0.0, 0.0))
    T = from_rotvec([-np.pi / 2, 0.0, 0.0]) @ from_rotvec([0.0, 0.0, -np.pi / 2])
    n = 1_000_000
    points = np.column_stack([rng.uniform(2, 40, n), rng.uniform(-15, 15, n), rng.uniform(-2, 2, n)])
    weights = rng.uniform(0.3, 3.0, n)
    D = rng.random((375, 1242)).astype(np.float32)
    scorer = EdgeScorer([make_edge_frame(points, weights, D, camera, centre=False)], camera)
    repeats = 5 if quick else 15
    ours_s = median_seconds(lambda: scorer.score(T), repeats=repeats)

    def reference() -> float:
        uv = camera.project(transform_points(T, points))
        ok = np.isfinite(uv).all(axis=1)
        return float(map_coordinates(D, [uv[ok, 1], uv[ok, 0]], order=1, cval=0.0) @ weights[ok])

    ref_s = median_seconds(reference, repeats=max(3, repeats // 3))
    mpts = n / ours_s / 1e6
    return BenchRow("edge-score-Mpts-per-s", mpts, n / ref_s / 1e6, "Mpts/s", ref_s / ours_s, ">= 20",
                    check(mpts, ">=", 20.0))


def rows(quick: bool) -> list[BenchRow]:
    out = [_edge_image_row(quick), _score_speed_row(quick)]
    out += _kitti_rows(quick)
    out += _sim_rows(quick)
    out.append(_sweep_time_row())
    return out
