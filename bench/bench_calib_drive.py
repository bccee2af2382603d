"""Targetless calibration on simulated drives: recorded by the rig simulator (``sim-rig drive``), read
back as a user's bag with each scan moved to its image's time by the bag's pose track, refined from
the truth and from starts 1-2 deg / 5-10 cm off, against the truth.

Cases are world seeds (each with its own rig: extrinsic seed = world seed, trajectory seed = world
seed + 100). Settings are chosen on the tuning seeds; the reporting seeds only report
(docs/benchmarks.md).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from fusionloc.bench.bench_calib import CalibCase, starts_around, targetless_cases, targetless_rows
from fusionloc.bench.common import BenchRow, check

TUNING_SEEDS = (0, 1, 2, 5, 6, 8)  # 5, 6 and 8 read run by run when the restarts were chosen
REPORTING_SEEDS = (21, 22, 23, 24, 25, 26)  # 9-20 (read run by run before earlier changes) in neither
RESOLUTION = (1280, 720)  # the rig camera's own size: at 640x360 a pixel is 2.9 cm at 10 m
FRAMES = 60


def drive_cases(world_seed: int, starts: int, *, deskew: bool = True, frames: int = FRAMES,
                resolution: tuple[int, int] = RESOLUTION) -> tuple[list[CalibCase], float]:
    """Targetless runs on one simulated drive (10 Hz camera): from the truth (returns how far it moved,
    cm) and from ``starts`` perturbed starts."""
    from fusionloc.calib.formats import read_calibration
    from fusionloc.dataset.recording import InputOptions, load_recording
    from fusionloc.sim.record import DriveConfig, record_drive

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "drive"
        record_drive(out, DriveConfig(frames=frames, seed=world_seed + 100, world_seed=world_seed,
                                      resolution=resolution, camera_hz=10.0, extrinsic_seed=world_seed))
        recording = load_recording(out / "recording.bag", InputOptions(move_to_images=deskew), progress=False)
        truth = read_calibration(out / "truth.yaml").T_cam_lidar
    return targetless_cases(recording, truth, starts_around(truth, starts, np.random.default_rng(world_seed)),
                            f"drive {world_seed}")


def targetless_time_row(frames: int = 100, resolution: tuple[int, int] = (1280, 720)) -> BenchRow:
    """Wall time of one targetless run on ``frames`` frames of a simulated drive, started at the truth;
    reference: OpenCV's edge images of the same frames (Sobel + ``cv2.distanceTransform``), a part of
    the work every edge-alignment refinement does once per frame."""
    import dataclasses
    import time

    import cv2

    from fusionloc.calib.edges import sobel_edges
    from fusionloc.calib.formats import read_calibration
    from fusionloc.calib.pipeline import CalibConfig, calibrate
    from fusionloc.dataset.recording import InputOptions, load_recording
    from fusionloc.sim.record import DriveConfig, record_drive

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "drive"
        record_drive(out, DriveConfig(frames=frames, seed=111, world_seed=11, resolution=resolution,
                                      camera_hz=10.0, extrinsic_seed=11))
        recording = load_recording(out / "recording.bag", InputOptions(), progress=False)
        truth = read_calibration(out / "truth.yaml").T_cam_lidar
        config = dataclasses.replace(CalibConfig(), max_targetless_frames=frames)
        start = time.perf_counter()
        run = calibrate(recording, config, targetless=True, T_init=truth, progress=False)
        ours_s = time.perf_counter() - start
        start = time.perf_counter()
        for view in run.views:
            E = sobel_edges(recording.images[view.image].image_rgb)
            cv2.distanceTransform((E < 0.1).astype(np.uint8), cv2.DIST_C, 3)
        ref_s = time.perf_counter() - start
    name = f"calib-targetless-{frames}-frames-s"
    used = len(run.views)
    return BenchRow(name, ours_s, ref_s, f"s ({used} frames {resolution[0]}x{resolution[1]}; reference: OpenCV "
                    "edge images of the same frames)", None, "<= 60", check(ours_s, "<=", 60.0) if used == frames
                    else False)


def rows(quick: bool) -> list[BenchRow]:
    starts = 1 if quick else 3
    out = []
    for name, seeds in (("tune", TUNING_SEEDS[:3] if quick else TUNING_SEEDS),
                        ("report", REPORTING_SEEDS[:2] if quick else REPORTING_SEEDS)):
        results = [drive_cases(seed, starts) for seed in seeds]
        out += targetless_rows(f"calib-drive-{name}", results, (0.05, 1.0), "from-truth-moves-cm", 0.5)
    out.append(targetless_time_row(30 if quick else 100))
    return out
