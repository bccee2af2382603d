"""Targetless calibration on a ray-cast road scene: poles give depth steps at their left and right
sides (vertical image edges, blind to a vertical shift), lane lines and a stop line give intensity
steps."""

from dataclasses import replace

import numpy as np
import pytest

from fusionloc.calib.camera import pinhole
from fusionloc.calib.fine import AXES, FineConfig
from fusionloc.calib.frames import CameraImage, LidarScan, Recording
from fusionloc.calib.observability import ObservabilityError
from fusionloc.calib.pipeline import CalibConfig, calibrate
from fusionloc.calib.transforms import from_rotvec, invert, perturb, to_rotvec

CAMERA = pinhole(480, 360, 390.0, 390.0, 239.5, 179.5)
# camera z forward = LiDAR x, camera x right = LiDAR -y, camera y down = LiDAR -z
R_CAM_LIDAR = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
GROUND_Z_M = -1.7
LANES_Y_M = (-5.3, -1.8, 1.8, 5.3)
LANE_HALF_WIDTH_M = 0.075
PAINT, ASPHALT, POLE, SKY = 0, 1, 2, 3


def cast(origin, directions, poles, stop_line_x):
    """Nearest surface (N,) of PAINT / ASPHALT / POLE / SKY along rays (N,3) from ``origin``, LiDAR frame,
    and its range (inf for the sky); poles are boxes (centre x, centre y, half width) from the road to
    4 m; the paint is the lane lines and a 0.4 m stop line across the road at ``stop_line_x``."""
    n = len(directions)
    hit, what = np.full(n, np.inf), np.full(n, SKY)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (GROUND_Z_M - origin[2]) / directions[:, 2]
        for cx, cy, half in poles:
            lo = np.array([cx - half, cy - half, GROUND_Z_M]) - origin
            hi = np.array([cx + half, cy + half, 4.0]) - origin
            a, b = lo / directions, hi / directions
            near, far = np.minimum(a, b).max(axis=1), np.maximum(a, b).min(axis=1)
            box = (near <= far) & (near > 0) & (near < hit)
            hit[box], what[box] = near[box], POLE
    road = (s > 0) & (s < hit)
    hit[road] = s[road]
    x, y = origin[0] + s * directions[:, 0], origin[1] + s * directions[:, 1]
    on_paint = np.min([np.abs(y - lane) for lane in LANES_Y_M], axis=0) <= LANE_HALF_WIDTH_M
    on_paint |= (np.abs(x - stop_line_x) <= 0.2) & (np.abs(y) < LANES_Y_M[-1])
    what[road] = np.where(on_paint[road], PAINT, ASPHALT)
    return what, hit


def scene_frame(rng, T_cam_lidar, stamp_ns):
    poles = [(rng.uniform(4, 16), side * rng.uniform(6, 9), 0.2) for side in (-1, 1) for _ in range(10)]
    stop_line_x = rng.uniform(8, 14)
    elevation = np.radians(np.arange(-15.0, 16.0, 2.0))
    azimuth = np.radians(np.arange(-50.0, 50.0, 0.2))
    el, az = np.meshgrid(elevation, azimuth, indexing="ij")
    rays = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)
    what, r = cast(np.zeros(3), rays, poles, stop_line_x)
    seen = np.isfinite(r) & (r < 60)
    intensity = np.array([180.0, 20.0, 40.0, 0.0])[what[seen]]
    rings = np.repeat(np.arange(len(elevation)), len(azimuth))[seen]
    scan = LidarScan.build(stamp_ns, rays[seen] * r[seen, None], rings, intensity=intensity)
    T_lidar_cam = invert(T_cam_lidar)
    u, v = np.meshgrid(np.arange(CAMERA.width, dtype=float), np.arange(CAMERA.height, dtype=float))
    directions = CAMERA.unproject(np.column_stack([u.ravel(), v.ravel()])) @ T_lidar_cam[:3, :3].T
    pixel, _ = cast(T_lidar_cam[:3, 3], directions, poles, stop_line_x)
    grey = np.array([235, 90, 30, 200], np.uint8)[pixel].reshape(CAMERA.height, CAMERA.width)
    return scan, CameraImage(stamp_ns, np.dstack([grey] * 3))


def vertical_error_cm(T_est, T_true):
    return float(to_rotvec(T_true @ np.linalg.inv(T_est))[1][1] * 100)


@pytest.fixture(scope="module")
def road():
    rng = np.random.default_rng(5)
    T_true = from_rotvec(np.radians([0.4, -0.3, 0.2]), [0.06, -0.12, 0.03])
    T_true[:3, :3] = T_true[:3, :3] @ R_CAM_LIDAR
    frames = [scene_frame(rng, T_true, k * 100_000_000) for k in range(6)]
    recording = Recording([s for s, _ in frames], [i for _, i in frames], CAMERA, None, "road scene")
    return recording, T_true


def test_paint_shows_the_vertical_of_a_scene_whose_depth_steps_alone_are_refused(road):
    recording, T_true = road
    start = perturb(T_true, np.radians([0.2, -0.2, 0.1]), [0.01, 0.03, -0.01])  # 3 cm off vertically (camera frame)
    config = CalibConfig(centre_window_px=0, fine=FineConfig(search_deg=1.0, search_cm=5.0, restarts=0,
                                                             near_restarts=0))
    run = calibrate(recording, config, targetless=True, T_init=start, progress=False)
    assert run.edge_points["intensity_steps"] > 200
    assert abs(vertical_error_cm(run.T_cam_lidar, T_true)) < 0.5
    assert run.fine.uncertainty[AXES[4]] < 5.0  # 1 sigma, cm: no longer unbounded
    with pytest.raises(ObservabilityError, match="frames have >= 100 LiDAR edge points"):
        calibrate(recording, replace(config, intensity_edge_weight=0.0), targetless=True, T_init=start,
                  progress=False)
