"""Targetless calibration on simulated drives: recorded by the rig simulator (``sim-rig drive``), read
back as a user's bag with each scan moved to its image's time by the bag's pose track, refined from
the truth and from starts 1-2 deg / 5-10 cm off, against the truth.

Cases are world seeds (each with its own rig: extrinsic seed = world seed, trajectory seed = world
seed + 100). Settings are chosen on the tuning seeds; the reporting seeds only report
(docs/benchmarks.md).
"""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import numpy as np

from fusionloc.bench.bench_calib import CalibCase, accuracy_rows, calib_case, starts_around
from fusionloc.bench.common import BenchRow, check
from fusionloc.errors import FusionlocError

TUNING_SEEDS = (0, 1, 2)
REPORTING_SEEDS = (3, 4, 5, 6, 7, 8)
RESOLUTION = (640, 360)
FRAMES = 60


def drive_cases(world_seed: int, starts: int, *, deskew: bool = True, frames: int = FRAMES,
                resolution: tuple[int, int] = RESOLUTION) -> tuple[list[CalibCase], float]:
    """Targetless runs on one simulated drive (10 Hz camera): from the truth (returns how far it moved,
    cm) and from ``starts`` perturbed starts."""
    from fusionloc.calib.formats import read_calibration
    from fusionloc.calib.pipeline import calibrate
    from fusionloc.dataset.recording import InputOptions, load_recording
    from fusionloc.sim.record import DriveConfig, record_drive

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "drive"
        record_drive(out, DriveConfig(frames=frames, seed=world_seed + 100, world_seed=world_seed,
                                      resolution=resolution, camera_hz=10.0, extrinsic_seed=world_seed))
        recording = load_recording(out / "recording.bag", InputOptions(move_to_images=deskew), progress=False)
        truth = read_calibration(out / "truth.yaml").T_cam_lidar
    cases, moved_cm = [], float("nan")
    for k, start in enumerate(starts_around(truth, starts, np.random.default_rng(world_seed))):
        try:
            run = calibrate(recording, targetless=True, T_init=start, progress=False)
        except FusionlocError as err:
            logging.getLogger(__name__).warning("drive %d: refused: %s", world_seed, err)
            cases.append(calib_case(None, truth))
            continue
        if k == 0:
            moved_cm = float(np.linalg.norm(run.T_cam_lidar[:3, 3] - truth[:3, 3]) * 100)
        cases.append(calib_case(run, truth))
    return cases, moved_cm


def rows(quick: bool) -> list[BenchRow]:
    starts = 1 if quick else 3
    out = []
    for name, seeds in (("tune", TUNING_SEEDS), ("report", REPORTING_SEEDS[:2] if quick else REPORTING_SEEDS)):
        cases, moved = [], []
        for seed in seeds:
            c, m = drive_cases(seed, starts)
            cases += c
            moved.append(m)
        out += accuracy_rows(f"calib-drive-{name}", cases, 0.05, 1.0)
        worst = float(np.nanmax(moved)) if np.isfinite(moved).any() else float("nan")
        out.append(BenchRow(f"calib-drive-{name}-from-truth-moves-cm", worst, None, "cm", None, "<= 0.5",
                            check(worst, "<=", 0.5)))
    return out
