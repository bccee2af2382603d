"""LiDAR-camera calibration: accuracy on simulated sweeps and on KITTI, run time, score speed.

- ``calib-sim-*``: in-memory sweeps of the rig simulator (12 board poses, random extrinsics
  within 10 deg / 20 cm of the default rig), coarse stage and final result against the truth.
- ``calib-kitti-*``: targetless refinement on KITTI frames 1-5 from perturbed starts (up to
  2 deg / 10 cm), against KITTI's own calibration.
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
from pathlib import Path

import numpy as np

from fusionloc.bench.common import BenchRow, check, median_seconds
from fusionloc.calib.frames import Recording
from fusionloc.calib.transforms import perturb, transform_error


def sim_sweep(poses: int, extrinsic_seed: int) -> tuple[Recording, np.ndarray]:
    """A 1280x720 sweep with 4 scans per pose rendered in memory (as ``sim-rig calib-sweep``)."""
    from fusionloc.sim.sweep import simulated_sweep

    sweep = simulated_sweep(poses, extrinsic_seed, resolution=(1280, 720), scans_per_pose=4,
                            seed=extrinsic_seed + 1000)
    return sweep.recording, sweep.T_cam_lidar


def _sim_rows(quick: bool) -> list[BenchRow]:
    from fusionloc.calib.pipeline import calibrate

    seeds = range(3) if quick else range(10)
    coarse, final = [], []
    for seed in seeds:
        recording, truth = sim_sweep(12, seed)
        try:
            run = calibrate(recording, progress=False, rng=seed)
        except Exception as err:  # a failed sweep counts as a miss, reported below
            logging.getLogger(__name__).warning("sim sweep %d failed: %s", seed, err)
            coarse.append((np.inf, np.inf))
            final.append((np.inf, np.inf))
            continue
        coarse.append(transform_error(run.coarse.T_cam_lidar, truth) if run.coarse else (np.inf, np.inf))
        final.append(transform_error(run.T_cam_lidar, truth))
    c, f = np.array(coarse), np.array(final)
    rows = []
    for name, arr, rot_max, cm_max in (("calib-sim", f, 0.05, 0.5), ("calib-sim-coarse", c, 1.0, 3.0)):
        rot, cm = float(np.median(arr[:, 0])), float(np.median(arr[:, 1]) * 100)
        rows.append(BenchRow(f"{name}-rot-deg-median", rot, None, "deg", None, f"<= {rot_max}",
                             check(rot, "<=", rot_max)))
        rows.append(BenchRow(f"{name}-trans-cm-median", cm, None, "cm", None, f"<= {cm_max}", check(cm, "<=", cm_max)))
    return rows


def _kitti_rows(quick: bool) -> list[BenchRow]:
    from fusionloc.calib.pipeline import calibrate
    from fusionloc.dataset.recording import InputOptions, load_recording

    root = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti" / "training"
    if not root.is_dir():
        return [BenchRow("calib-kitti-rot-deg-median", float("nan"), None, "deg (no data)", None, "<= 0.2", None)]
    recording = load_recording(root, InputOptions(kitti_frames=(1, 5)), progress=False)
    T_kitti = recording.T_cam_lidar_init
    rng = np.random.default_rng(7)
    errors = []
    for _ in range(8):
        axis, shift = rng.normal(size=3), rng.normal(size=3)
        rot = axis / np.linalg.norm(axis) * np.radians(2.0) * rng.uniform(0.5, 1.0)
        trans = shift / np.linalg.norm(shift) * 0.10 * rng.uniform(0.5, 1.0)
        run = calibrate(recording, targetless=True, T_init=perturb(T_kitti, rot, trans), progress=False)
        errors.append(transform_error(run.T_cam_lidar, T_kitti))
    e = np.array(errors)
    rot, cm = float(np.median(e[:, 0])), float(np.median(e[:, 1]) * 100)
    return [BenchRow("calib-kitti-rot-deg-median", rot, None, "deg", None, "<= 0.2", check(rot, "<=", 0.2)),
            BenchRow("calib-kitti-trans-cm-median", cm, None, "cm", None, "<= 5", check(cm, "<=", 5.0))]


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
