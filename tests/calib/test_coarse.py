import numpy as np
import pytest

from fusionloc.calib.camera import pinhole
from fusionloc.calib.coarse import CoarseConfig, PoseObservation, estimate_coarse, kabsch
from fusionloc.calib.detect_cloud import CloudDetection
from fusionloc.calib.detect_image import ImageDetection
from fusionloc.calib.target import DEFAULT_TARGET
from fusionloc.calib.transforms import from_rotvec, make_transform, transform_error, transform_points
from fusionloc.errors import CalibrationError, GeometryError

CAMERA = pinhole(640, 480, 500.0, 500.0, 319.5, 239.5)
R_CAM_LIDAR = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def observations(rng, T_cam_lidar, n, *, tilt=0.35, pixel_noise=0.3, decoy=False):
    """Board poses in front of the LiDAR; cloud centres and image hypotheses from the truth."""
    holes = DEFAULT_TARGET.hole_centers_board()
    out = []
    for i in range(n):
        R_lidar_board = np.column_stack([[0, -1, 0], [0, 0, -1], [1, 0, 0]]).astype(float)
        T_lidar_board = make_transform(R_lidar_board, [rng.uniform(2, 5), rng.uniform(-1, 1), rng.uniform(-0.3, 0.3)])
        T_lidar_board = T_lidar_board @ from_rotvec(rng.uniform(-tilt, tilt, 3) * [1, 1, 0.3])
        centres_lidar = transform_points(T_lidar_board, holes)
        cloud = CloudDetection(centres_lidar + rng.normal(0, 0.002, (4, 3)), T_lidar_board, np.zeros((0, 3)), 500)
        centres_cam = transform_points(T_cam_lidar, centres_lidar)
        px = CAMERA.project(centres_cam) + rng.normal(0, pixel_noise, (4, 2))
        hyps = [ImageDetection(px, np.full(4, 30.0), T_cam_lidar @ T_lidar_board, centres_cam)]
        if decoy:  # a shadow-like pattern elsewhere in the image, listed first
            hyps.insert(0, ImageDetection(px + [120.0, 90.0], np.full(4, 30.0), T_cam_lidar @ T_lidar_board,
                                          centres_cam + [0.8, 0.6, 0.0]))
        out.append(PoseObservation(f"pose {i}", cloud, hyps))
    return out


def test_kabsch_recovers_a_random_transform():
    rng = np.random.default_rng(0)
    T = from_rotvec(rng.normal(size=3), rng.normal(size=3))
    src = rng.normal(size=(10, 3))
    np.testing.assert_allclose(kabsch(src, transform_points(T, src)), T, atol=1e-9)
    with pytest.raises(GeometryError, match="collinear"):
        kabsch(np.outer(np.arange(5.0), [1, 2, 3]), np.outer(np.arange(5.0), [1, 2, 3]))


@pytest.mark.parametrize("seed", [1, 2])
def test_coarse_recovers_the_extrinsic_with_decoys(seed):
    rng = np.random.default_rng(seed)
    T_true = make_transform(R_CAM_LIDAR, [0.05, -0.1, -0.08]) @ from_rotvec(rng.normal(0, 0.1, 3), [0, 0, 0])
    obs = observations(rng, T_true, 6, decoy=True)
    result = estimate_coarse(obs, CAMERA)
    rot_deg, trans_m = transform_error(result.T_cam_lidar, T_true)
    assert rot_deg < 0.3 and trans_m < 0.02
    assert len(result.used) == 6 and result.reprojection_rms_px < 1.5


def test_wrong_pose_is_rejected_with_a_reason():
    rng = np.random.default_rng(3)
    T_true = make_transform(R_CAM_LIDAR, [0.05, -0.1, -0.08])
    obs = observations(rng, T_true, 5)
    bad = obs[2]
    wrong = ImageDetection(bad.images[0].centres_px + [60.0, -40.0], bad.images[0].radii_px,
                           bad.images[0].T_cam_board, bad.images[0].centres_cam + [0.4, -0.3, 0.0])
    obs[2] = PoseObservation(bad.name, bad.cloud, [wrong])
    result = estimate_coarse(obs, CAMERA)
    assert "pose 2" in result.rejected and "pose 2" not in result.used
    assert transform_error(result.T_cam_lidar, T_true)[0] < 0.3


def test_fewer_than_three_poses():
    rng = np.random.default_rng(4)
    obs = observations(rng, make_transform(R_CAM_LIDAR, [0, 0, 0]), 2)
    with pytest.raises(CalibrationError, match="2 usable board poses, need at least 3.*pose 9: no board"):
        estimate_coarse(obs, CAMERA, rejected={"pose 9": "no board"})


def test_parallel_boards_are_degenerate():
    rng = np.random.default_rng(5)
    obs = observations(rng, make_transform(R_CAM_LIDAR, [0, 0, 0]), 4, tilt=0.0)
    with pytest.raises(GeometryError, match="parallel.*rotation about the board normal is unobservable"):
        estimate_coarse(obs, CAMERA, CoarseConfig(min_normal_spread_deg=5.0))
