"""Particle filter: step time at 1k and 10k particles, systematic resampling against filterpy, the
filtered-over-raw median translation error on a synthetic drive with outliers, and the time of one
relocalized frame (range channel + PoseNet + filter) at the paper's input size."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from fusionloc.bench.common import BenchRow, check, median_seconds
from fusionloc.reloc.particle_filter import FilterConfig, ParticleFilter, filter_sequence, systematic_resample
from fusionloc.reloc.synthetic import noisy_measurements, vehicle_trajectory

# The synthetic regressor: Gaussian noise of 1 m per axis and 3 deg per rotation axis, 5 % gross outliers
# (30 m per axis). MATCHED sets the position sigma to that noise and widens the quaternion-distance sigma
# to 0.06 (the noise gives 0.026): a flatter orientation likelihood leaves more effective particles for
# the position. ``pf-error-ratio-val-sigmas`` instead estimates both sigmas from a held-out drive
# (``noise_matched_config``, what ``eval-reloc --sigma-from`` does).
POS_STD_M = 1.0
ROT_STD_RAD = np.radians(3.0)
OUTLIER_FRACTION = 0.05
MATCHED = FilterConfig(sigma_position_m=POS_STD_M, sigma_orientation=0.06, angular_velocity_noise_rad_s=0.05,
                       init_velocity_m_s=5.0, gate_position_m=3.0 * POS_STD_M)


def step_ms(particles: int, steps: int) -> float:
    """Median time (ms) of one full step (predict, weight, estimate, resample) along a noisy drive."""
    stamps, T_true = vehicle_trajectory(steps + 1, rng=0)
    T_meas, _ = noisy_measurements(T_true, POS_STD_M, ROT_STD_RAD, rng=1)
    pf = ParticleFilter(dataclasses.replace(MATCHED, particles=particles), rng=2)
    pf.step(T_meas[0], int(stamps[0]))
    times = np.empty(steps)
    for k in range(1, steps + 1):
        start = time.perf_counter()
        pf.step(T_meas[k], int(stamps[k]))
        times[k - 1] = time.perf_counter() - start
    return float(np.median(times) * 1e3)


def resample_rows(quick: bool) -> BenchRow:
    from filterpy.monte_carlo import systematic_resample as filterpy_resample

    n = 1000
    rng = np.random.default_rng(3)
    weights = np.exp(rng.normal(0.0, 1.5, n))
    weights /= weights.sum()
    # Same distribution of counts: both draw every particle floor(N w) or ceil(N w) times, with the
    # same mean over repeated draws.
    draws = 100 if quick else 300
    np.random.seed(4)  # noqa: NPY002 - filterpy draws from numpy's global state
    ours_counts = np.array([np.bincount(systematic_resample(weights, rng), minlength=n) for _ in range(draws)])
    ref_counts = np.array([np.bincount(filterpy_resample(weights), minlength=n) for _ in range(draws)])
    expected = n * weights
    bounded = all(np.all((c >= np.floor(expected - 1e-9)) & (c <= np.ceil(expected + 1e-9)))
                  for c in (ours_counts, ref_counts))
    same_mean = bool(np.abs(ours_counts.mean(0) - ref_counts.mean(0)).max() < 6 * 0.5 / np.sqrt(draws))
    repeats = 21 if quick else 101
    t_ours = median_seconds(lambda: systematic_resample(weights, rng), repeats)
    t_ref = median_seconds(lambda: filterpy_resample(weights), repeats)
    ratio = t_ref / t_ours
    return BenchRow("pf-resample-vs-filterpy", t_ours * 1e6, t_ref * 1e6, "us", ratio, ">= 10",
                    bool(check(ratio, ">=", 10.0)) and bounded and same_mean)


def error_ratio_row(quick: bool) -> BenchRow:
    frames = 300 if quick else 1200
    stamps, T_true = vehicle_trajectory(frames, rng=5)
    T_meas, _ = noisy_measurements(T_true, POS_STD_M, ROT_STD_RAD, OUTLIER_FRACTION, rng=6)
    out = filter_sequence(stamps, T_meas, MATCHED, rng=7)
    raw = float(np.median(np.linalg.norm(T_meas[:, :3, 3] - T_true[:, :3, 3], axis=1)))
    filtered = float(np.median(np.linalg.norm(out.T_world_cam[:, :3, 3] - T_true[:, :3, 3], axis=1)))
    ratio = filtered / raw
    return BenchRow("pf-error-ratio", filtered, raw, "m (median)", ratio, "<= 0.5", check(ratio, "<=", 0.5))


def _frame_ms(reloc: Any, rgb: np.ndarray, points_lidar: np.ndarray, frames: int, cuda: bool) -> float:
    """Median time (ms) of one Relocalizer step on the same frame at advancing stamps."""
    import torch

    stamp = [0]

    def frame() -> None:
        stamp[0] += 100_000_000
        reloc.step(rgb, points_lidar, stamp[0])
        if cuda:
            torch.cuda.synchronize()

    return median_seconds(frame, repeats=frames, warmup=2) * 1e3


def relocalize_rows(quick: bool) -> list[BenchRow]:
    """Per-frame time of :class:`Relocalizer.step`: 1280x720 image, VLP-16-like scan, 455x256 stored
    frames, 224 px crop, rgbd GoogLeNet PoseNet (untrained weights: the time does not depend on them),
    1000 particles; on the CPU and, where there is one, on the GPU."""
    import torch

    from fusionloc.bench.bench_projection import T_CAM_LIDAR, vlp16_like_scan
    from fusionloc.calib.camera import pinhole
    from fusionloc.calib.formats import Calibration
    from fusionloc.reloc.data import Normalization
    from fusionloc.reloc.inference import Predictor
    from fusionloc.reloc.posenet import PoseNet
    from fusionloc.reloc.relocalizer import Relocalizer, RenderSettings
    from fusionloc.reloc.run_config import TrainConfig

    rng = np.random.default_rng(8)
    camera = pinhole(1280, 720, 700.0, 700.0, 640.0, 360.0)
    calib = Calibration(T_CAM_LIDAR, camera)
    points_lidar = vlp16_like_scan(rng)
    rgb = rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8)
    torch.manual_seed(0)
    checkpoint = {
        "config": TrainConfig(dataset="bench").to_dict(),
        "normalization": Normalization(np.full(4, 0.5, np.float32), np.full(4, 0.25, np.float32),
                                       np.zeros(3)).to_state(),
        "train_positions_m": torch.zeros((1, 3), dtype=torch.float64),
        "model": PoseNet(4).state_dict(),
    }
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    out = []
    for device in devices:
        reloc = Relocalizer(Predictor(checkpoint, device=device, source="bench"), calib, FilterConfig(),
                            settings=RenderSettings((455, 256), "euclidean", "bench"), rng=0)
        ms = _frame_ms(reloc, rgb, points_lidar, 5 if quick else 15, device == "cuda")
        name = "relocalize-frame-ms" if device == "cpu" else "relocalize-frame-ms-gpu"
        out.append(BenchRow(name, ms, None, "ms/frame", None, "", None))
    return out


def error_ratio_val_sigmas_row(quick: bool) -> BenchRow:
    from fusionloc.reloc.evaluate import noise_matched_config

    _, T_val = vehicle_trajectory(300, rng=11)
    T_val_meas, _ = noisy_measurements(T_val, POS_STD_M, ROT_STD_RAD, OUTLIER_FRACTION, rng=12)
    config = noise_matched_config(MATCHED, T_val_meas, T_val)
    stamps, T_true = vehicle_trajectory(300 if quick else 1200, rng=5)
    T_meas, _ = noisy_measurements(T_true, POS_STD_M, ROT_STD_RAD, OUTLIER_FRACTION, rng=6)
    out = filter_sequence(stamps, T_meas, config, rng=7)
    raw = float(np.median(np.linalg.norm(T_meas[:, :3, 3] - T_true[:, :3, 3], axis=1)))
    filtered = float(np.median(np.linalg.norm(out.T_world_cam[:, :3, 3] - T_true[:, :3, 3], axis=1)))
    return BenchRow("pf-error-ratio-val-sigmas", filtered, raw, "m (median)", filtered / raw, "", None)


def rows(quick: bool) -> list[BenchRow]:
    steps = 200 if quick else 1000
    ms_1k = step_ms(1000, steps)
    ms_10k = step_ms(10000, steps // 4)
    return [
        BenchRow("pf-update-1k-ms", ms_1k, None, "ms/step", None, "<= 0.5", check(ms_1k, "<=", 0.5)),
        BenchRow("pf-update-10k-ms", ms_10k, None, "ms/step", None, "<= 5", check(ms_10k, "<=", 5.0)),
        resample_rows(quick),
        error_ratio_row(quick),
        error_ratio_val_sigmas_row(quick),
        *relocalize_rows(quick),
    ]
