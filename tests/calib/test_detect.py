import numpy as np
import pytest

from fusionloc.calib.detect_cloud import detect_board_cloud
from fusionloc.calib.detect_image import detect_board_image
from fusionloc.calib.target import DEFAULT_TARGET
from fusionloc.calib.transforms import transform_points
from fusionloc.errors import CalibrationError, InputError


def pose_scans(sweep, pose):
    n = sweep.scans_per_pose
    return [(s.points_lidar, s.rings) for s in sweep.recording.scans[pose * n:(pose + 1) * n]]


def test_cloud_holes_match_the_simulated_board(sweep):
    found = 0
    for pose, T_lidar_board in enumerate(sweep.T_lidar_boards):
        truth = transform_points(T_lidar_board, DEFAULT_TARGET.hole_centers_board())
        try:
            det = detect_board_cloud(pose_scans(sweep, pose), DEFAULT_TARGET, rng=pose)
        except CalibrationError:
            continue
        found += 1
        assert np.linalg.norm(det.centres_lidar - truth, axis=1).max() < 0.015
        assert abs(det.T_lidar_board[:3, 2] @ T_lidar_board[:3, 2]) > np.cos(np.radians(2))
    assert found >= 4


def test_image_holes_match_the_simulated_board(sweep):
    cam = sweep.recording.camera
    found = 0
    for pose, T_lidar_board in enumerate(sweep.T_lidar_boards):
        truth_px = cam.undistorted().project(
            transform_points(sweep.T_cam_lidar @ T_lidar_board, DEFAULT_TARGET.hole_centers_board()))
        image = sweep.recording.images[pose * sweep.scans_per_pose].image_rgb
        try:
            hypotheses = detect_board_image(image, cam, DEFAULT_TARGET)
        except CalibrationError:
            continue
        errors = [np.linalg.norm(h.centres_px - truth_px, axis=1).max() for h in hypotheses]
        found += min(errors) < 4.0
    assert found >= 3


def test_no_board_in_the_cloud_says_why():
    rng = np.random.default_rng(0)
    wall = np.column_stack([np.full(3000, 4.0), rng.uniform(-5, 5, 3000), rng.uniform(-1, 1, 3000)])
    rings = np.digitize(wall[:, 2], np.linspace(-1, 1, 16))
    with pytest.raises(CalibrationError, match="cloud: no plane segment of the board's size"):
        detect_board_cloud([(wall, rings)], DEFAULT_TARGET)


def test_cloud_input_errors():
    with pytest.raises(CalibrationError, match="empty"):
        detect_board_cloud([(np.zeros((0, 3)), np.zeros(0, int))], DEFAULT_TARGET)
    with pytest.raises(InputError, match="scan 0 points: contains NaN"):
        detect_board_cloud([(np.full((5, 3), np.nan), np.zeros(5, int))], DEFAULT_TARGET)


def test_no_board_in_the_image_says_why(sweep):
    blank = np.full((sweep.recording.camera.height, sweep.recording.camera.width, 3), 128, np.uint8)
    with pytest.raises(CalibrationError, match="image: found 0 holes"):
        detect_board_image(blank, sweep.recording.camera, DEFAULT_TARGET)
