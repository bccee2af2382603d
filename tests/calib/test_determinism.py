"""Same input and seed -> the same calibration, bit for bit, whatever the number of pose workers."""

from dataclasses import replace

import cv2
import numpy as np

from fusionloc.calib.detect_cloud import detect_board_cloud
from fusionloc.calib.edges import sobel_edges
from fusionloc.calib.pipeline import CalibConfig, calibrate
from fusionloc.calib.static_segments import static_segments


def test_edge_image_does_not_depend_on_buffer_alignment():
    # The same image at different heap states: the gradient buffers land at different alignments,
    # which must not change a single bit of E.
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 256, (180, 320), dtype=np.uint8), (0, 0), 1.5)
    held = []
    results = set()
    for k in range(40):
        held.append(np.empty(3 * k + 1, dtype=np.uint8))
        results.add(sobel_edges(image).tobytes())
    assert len(results) == 1


def test_board_detection_in_the_cloud_repeats_with_the_seed(sweep):
    recording = sweep.recording
    config = CalibConfig()
    segments = static_segments(recording.scans, recording.images, config.static)
    assert segments
    for seg in segments:
        scans = [(s.points_lidar, s.rings) for s in recording.scans[seg.start:seg.stop]]
        found = [detect_board_cloud(scans, config.target, config.cloud, rng=5) for _ in range(4)]
        for other in found[1:]:
            np.testing.assert_array_equal(other.centres_lidar, found[0].centres_lidar)
            np.testing.assert_array_equal(other.rim_points, found[0].rim_points)
            assert other.board_points == found[0].board_points


def _assert_same_run(a, b):
    np.testing.assert_array_equal(a.coarse.T_cam_lidar, b.coarse.T_cam_lidar)
    assert a.coarse.used == b.coarse.used
    np.testing.assert_array_equal(a.T_cam_lidar, b.T_cam_lidar)
    assert a.fine.score == b.fine.score
    np.testing.assert_array_equal(a.fine.frame_scores, b.fine.frame_scores)
    assert a.fine.uncertainty == b.fine.uncertainty
    assert a.fine.evaluations == b.fine.evaluations


def test_calibration_repeats_bit_for_bit_with_one_and_two_workers(sweep):
    config = CalibConfig(workers=1)
    first = calibrate(sweep.recording, config, progress=False, rng=11)
    again = calibrate(sweep.recording, config, progress=False, rng=11)
    two_workers = calibrate(sweep.recording, replace(config, workers=2), progress=False, rng=11)
    _assert_same_run(first, again)
    _assert_same_run(first, two_workers)
