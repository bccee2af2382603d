import numpy as np
import pytest

from fusionloc.calib.frames import CameraImage, LidarScan
from fusionloc.calib.static_segments import StaticConfig, static_segments, still_runs
from fusionloc.errors import CalibrationError, InputError

MS = 1_000_000


def scene(rng, board_y, board_x=3.0):
    wall = np.column_stack([np.full(2000, 8.0), rng.uniform(-4, 4, 2000), rng.uniform(-1, 1, 2000)])
    board = np.column_stack([np.full(300, board_x), rng.uniform(-0.7, 0.7, 300) + board_y,
                             rng.uniform(-0.6, 0.6, 300)])
    return np.concatenate([wall, board]) + rng.normal(0, 0.01, (2300, 3))


def sweep(rng, holds, moving=2):
    scans, t = [], 0
    base = np.random.default_rng(99)
    fixed = {y: scene(base, y) for y, _ in holds}
    for y, count in holds:
        for _ in range(count):
            scans.append(LidarScan.build(t * 100 * MS, fixed[y] + rng.normal(0, 0.005, fixed[y].shape)))
            t += 1
        for k in range(moving):  # the board on its way to the next placement
            scans.append(LidarScan.build(t * 100 * MS, scene(rng, y + 0.5 * (k + 1), 3.0 + 0.6 * (k + 1))))
            t += 1
    return scans


def test_still_runs_and_pairing():
    rng = np.random.default_rng(0)
    scans = sweep(rng, [(0.0, 5), (1.5, 4), (-1.5, 6)])
    runs = still_runs(scans)
    assert runs == [(0, 5), (7, 11), (13, 19)]
    images = [CameraImage(s.stamp_ns + 3 * MS, np.zeros((2, 2, 3), np.uint8)) for s in scans]
    segments = static_segments(scans, images)
    assert [(s.start, s.stop) for s in segments] == runs
    for seg in segments:
        assert seg.start <= seg.image < seg.stop and seg.gap_ns == 3 * MS


def test_image_scan_gap_too_large():
    rng = np.random.default_rng(1)
    scans = sweep(rng, [(0.0, 4)])
    images = [CameraImage(scans[-1].stamp_ns + 900 * MS, np.zeros((2, 2, 3), np.uint8))]
    with pytest.raises(CalibrationError, match=r"nearest image is \d+ ms from its scans \(more than 60 ms\)"):
        static_segments(scans, images, StaticConfig())


def test_empty_and_nan_scans_are_refused():
    with pytest.raises(InputError, match="empty"):
        LidarScan.build(0, np.zeros((0, 3)), source="scan 7")
    with pytest.raises(InputError, match="scan 7: 1 points are NaN"):
        LidarScan.build(0, np.array([[1.0, 2.0, np.nan], [1.0, 1.0, 1.0]]), source="scan 7")
