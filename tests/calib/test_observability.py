import cv2
import numpy as np
import pytest

from fusionloc.calib.camera import pinhole
from fusionloc.calib.edge_score import EdgeScorer, make_edge_frame
from fusionloc.calib.edges import edge_distance_image
from fusionloc.calib.fine import AXES, FineResult
from fusionloc.calib.observability import ObservabilityConfig, ObservabilityError, check_observability
from fusionloc.calib.pipeline import CalibrationRun
from fusionloc.calib.transforms import from_rotvec, transform_points
from fusionloc.errors import CalibrationError, InputError

CAMERA = pinhole(320, 240, 260.0, 260.0, 159.5, 119.5, (0.0, 0.0, 0.0, 0.0, 0.0))
T_CAM_LIDAR = from_rotvec(np.array([-1.2, 1.2, -1.2]) / np.sqrt(3) * 2.094, [0.05, -0.1, 0.02])


def segments_frame(segments_cam):
    """An edge frame of 3-D segments (pairs of camera-frame points): drawn as lines in the image,
    sampled as LiDAR edge points."""
    image = np.zeros((CAMERA.height, CAMERA.width), np.uint8)
    points = []
    for a, b in segments_cam:
        t = np.linspace(0, 1, 60)[:, None]
        line = a + t * (b - a)
        uv = CAMERA.project(line)
        cv2.line(image, tuple(int(v) for v in uv[0]), tuple(int(v) for v in uv[-1]), 255, 2)
        points.append(line)
    P = transform_points(np.linalg.inv(T_CAM_LIDAR), np.concatenate(points))
    return make_edge_frame(P, np.ones(len(P)), edge_distance_image(np.dstack([image] * 3)), CAMERA)


def scene(rng, *, vertical_only=False, depth=None):
    segments = []
    for _ in range(10):
        z = depth if depth is not None else rng.uniform(3, 15)
        x, y = rng.uniform(-0.5, 0.5) * z, rng.uniform(-0.35, 0.35) * z
        length = rng.uniform(0.1, 0.25) * z
        angle = np.pi / 2 if vertical_only else rng.uniform(0, np.pi)
        d = np.array([np.cos(angle), np.sin(angle), 0.0]) * length / 2
        c = np.array([x, y, z])
        segments.append((c - d, c + d))
    return segments_frame(segments)


def test_a_varied_scene_passes_without_warnings():
    rng = np.random.default_rng(0)
    scorer = EdgeScorer([scene(rng) for _ in range(3)], CAMERA)
    obs = check_observability(scorer, T_CAM_LIDAR)
    assert obs.usable_frames == 3 and obs.warnings == () and obs.unconstrained_axes == ()


def test_one_frame_is_refused():
    rng = np.random.default_rng(1)
    scorer = EdgeScorer([scene(rng)], CAMERA)
    with pytest.raises(ObservabilityError, match=r"1 of 1 frames have >= 100 LiDAR edge points in view.*refusing"):
        check_observability(scorer, T_CAM_LIDAR)
    assert issubclass(ObservabilityError, CalibrationError)


def test_frames_with_too_few_edge_points_do_not_count():
    rng = np.random.default_rng(2)
    scorer = EdgeScorer([scene(rng) for _ in range(2)], CAMERA)
    with pytest.raises(ObservabilityError, match=r"0 of 2 frames have >= 5000"):
        check_observability(scorer, T_CAM_LIDAR, ObservabilityConfig(min_edge_points=5000))
    with pytest.raises(InputError, match="min_frames"):
        ObservabilityConfig(min_frames=0)


def test_parallel_edges_name_the_motion_along_them():
    rng = np.random.default_rng(3)
    scorer = EdgeScorer([scene(rng, vertical_only=True) for _ in range(3)], CAMERA)
    obs = check_observability(scorer, T_CAM_LIDAR)
    assert obs.unconstrained_axes == ("rot_x_deg", "trans_y_cm")
    assert "image edges nearly parallel" in obs.warnings[0]


def test_one_depth_confounds_translation_with_rotation():
    rng = np.random.default_rng(4)
    scorer = EdgeScorer([scene(rng, depth=8.0) for _ in range(3)], CAMERA)
    obs = check_observability(scorer, T_CAM_LIDAR)
    assert obs.inverse_depth_spread < 0.01
    assert set(obs.unconstrained_axes) == {"trans_x_cm", "trans_y_cm"}


def test_a_run_reports_the_unconstrained_axes_with_the_poorly_observed_ones():
    rng = np.random.default_rng(5)
    frames = [scene(rng, vertical_only=True) for _ in range(3)]
    scorer = EdgeScorer(frames, CAMERA)
    obs = check_observability(scorer, T_CAM_LIDAR)
    fine = FineResult(T_CAM_LIDAR, 1.0, np.ones(3), 0.5, dict.fromkeys(AXES, 0.01), poorly_observed=["trans_z_cm"])
    run = CalibrationRun(T_CAM_LIDAR, fine, observability=obs)
    assert run.poorly_observed == ["rot_x_deg", "trans_y_cm", "trans_z_cm"]  # in axis order, no repeats
