import numpy as np
import pytest

from fusionloc.calib.camera import CameraModel, pinhole
from fusionloc.calib.formats import read_kitti_object_calib, read_kitti_txt
from fusionloc.calib.projection import lidar_range_image, project_points, range_image, zbuffer
from fusionloc.calib.transforms import from_rotvec


def test_zbuffer_keeps_nearest_return():
    cam = pinhole(8, 6, 10, 10, 3.0, 2.0)
    # three points on the same ray through pixel (3, 2), at 4, 2 and 6 m; one more elsewhere
    ray = np.array([0.0, 0.0, 1.0])
    P = np.vstack([ray * 4, ray * 2, ray * 6, [1.0, 1.0, 5.0]])
    proj = project_points(P, cam, mode="z")
    img, visible = zbuffer(proj.pixel_index, proj.range_m, (6, 8))
    assert img[2, 3] == pytest.approx(2.0)
    assert img[4, 5] == pytest.approx(5.0)
    assert (img > 0).sum() == 2
    assert visible.tolist() == [False, True, False, True]


def test_pixel_rounding_and_bounds():
    cam = pinhole(4, 3, 1, 1, 0, 0)
    # u = x/z: 0.49 -> col 0, 0.5 -> col 1, -0.5 -> col 0, -0.51 -> outside, 3.49 -> col 3, 3.5 -> outside
    xs = np.array([0.49, 0.5, -0.5, -0.51, 3.49, 3.5])
    P = np.column_stack([xs, np.zeros_like(xs), np.ones_like(xs)])
    proj = project_points(P, cam)
    assert proj.in_image.tolist() == [True, True, True, False, True, False]
    assert proj.pixel_index[proj.in_image].tolist() == [0, 1, 0, 3]


def test_range_modes_and_behind_camera():
    cam = pinhole(100, 100, 50, 50, 49.5, 49.5)
    P = np.array([[3.0, 4.0, 12.0], [0.0, 0.0, -5.0]])
    eu = range_image(P, cam, mode="euclidean")
    z = range_image(P, cam, mode="z")
    assert eu.max() == pytest.approx(13.0) and z.max() == pytest.approx(12.0)
    assert (eu > 0).sum() == 1


def test_range_image_matches_brute_force_with_distortion():
    rng = np.random.default_rng(3)
    cam = CameraModel("pinhole", 64, 48, np.array([[40.0, 0, 31.5], [0, 40, 23.5], [0, 0, 1]]),
                      np.array([-0.2, 0.03, 0.001, -0.001, 0.0]))
    P = np.column_stack([rng.uniform(-6, 6, 3000), rng.uniform(-4, 4, 3000), rng.uniform(1, 8, 3000)])
    img = range_image(P, cam)
    uv = cam.project(P)
    col, row = np.floor(uv[:, 0] + 0.5).astype(int), np.floor(uv[:, 1] + 0.5).astype(int)
    ref = np.zeros((48, 64), np.float32)
    r = np.linalg.norm(P, axis=1)
    for c, rr, d in zip(col, row, r, strict=True):
        if 0 <= c < 64 and 0 <= rr < 48 and (ref[rr, c] == 0 or d < ref[rr, c]):
            ref[rr, c] = d
    np.testing.assert_allclose(img, ref, rtol=1e-6)


def test_kitti_projection_matches_raw_matrices(kitti_dir):
    """Our reader + camera model against the independent P2 @ R0_rect @ Tr_velo_to_cam."""
    import cv2

    for frame in ["000000", "000003"]:
        image = cv2.imread(str(kitti_dir / "image_2" / f"{frame}.png"))
        h, w = image.shape[:2]
        camera, T_cam_lidar = read_kitti_object_calib(kitti_dir / "calib" / f"{frame}.txt", w, h)
        scan = np.fromfile(kitti_dir / "velodyne" / f"{frame}.bin", dtype=np.float32).reshape(-1, 4)
        P_lidar = scan[:, :3].astype(np.float64)
        raw = read_kitti_txt(kitti_dir / "calib" / f"{frame}.txt")
        P2 = raw["P2"].reshape(3, 4)
        R0 = np.eye(4)
        R0[:3, :3] = raw["R0_rect"].reshape(3, 3)
        Tr = np.vstack([raw["Tr_velo_to_cam"].reshape(3, 4), [0, 0, 0, 1]])
        hom = (P2 @ R0 @ Tr @ np.column_stack([P_lidar, np.ones(len(P_lidar))]).T).T
        front = hom[:, 2] > 1.0
        ref_uv = hom[front, :2] / hom[front, 2:]
        proj = project_points((T_cam_lidar[:3, :3] @ P_lidar.T).T + T_cam_lidar[:3, 3], camera)
        np.testing.assert_allclose(proj.uv[front], ref_uv, atol=1e-6)
        img = lidar_range_image(P_lidar, T_cam_lidar, camera)
        assert img.shape == (h, w) and 5_000 < (img > 0).sum() < 40_000


def test_lidar_range_image_uses_extrinsic():
    cam = pinhole(32, 32, 16, 16, 15.5, 15.5)
    T_cam_lidar = from_rotvec([0, 0, 0], [0, 0, 1.0])  # camera 1 m behind the LiDAR along z
    img = lidar_range_image(np.array([[0.0, 0.0, 2.0]]), T_cam_lidar, cam)
    assert img.max() == pytest.approx(3.0)


def test_fused_lidar_kernel_equals_numpy_path():
    from fusionloc.calib.transforms import transform_points

    rng = np.random.default_rng(7)
    for model, dist in [("pinhole", [-0.17, 0.025, 0.001, -0.0005, 0.001]), ("fisheye", [0.02, -0.01, 0.003, 0.0])]:
        cam = CameraModel(model, 320, 200, np.array([[180.0, 0, 160], [0, 180, 100], [0, 0, 1]]), np.array(dist))
        P = rng.uniform(-20, 20, (20000, 3))
        T = from_rotvec(rng.normal(0, 0.3, 3), rng.normal(0, 0.3, 3))
        for mode in ("euclidean", "z"):
            fused = lidar_range_image(P.astype(np.float32), T, cam, mode=mode)
            ref = range_image(transform_points(T, P.astype(np.float32).astype(np.float64)), cam, mode=mode)
            same = np.isclose(fused, ref, rtol=1e-6, atol=0)
            assert same.mean() > 0.999 and (ref > 0).sum() > 1000


def test_points_beyond_the_fold_of_a_strong_distortion_never_reach_the_image():
    # k1 = -0.6: r (1 + k1 r^2) peaks at r = 0.745 and maps r = 1.29 back onto the optical axis' side
    cam = pinhole(320, 200, 180.0, 180.0, 160.0, 100.0, (-0.6, 0.0, 0.0, 0.0, 0.0))
    assert cam.max_valid_r2 == pytest.approx(1 / 1.8)
    r = np.linspace(0.05, 1.25, 400)  # normalised radius along x, at 10 m depth
    P = np.column_stack([r * 10.0, np.zeros_like(r), np.full_like(r, 10.0)])
    folded = r * r >= cam.max_valid_r2
    assert folded.any() and (~folded).any()
    u_plain = cam.K[0, 2] + cam.K[0, 0] * cam.distort(P[:, :2] / 10.0)[:, 0]
    assert ((u_plain[folded] >= 0) & (u_plain[folded] < 320)).any()  # without the guard: ghosts in the image
    proj = project_points(P, cam)
    assert not proj.in_image[folded].any() and proj.in_image[~folded].any()
    fused = lidar_range_image(P, np.eye(4), cam)
    ref = range_image(P, cam)
    np.testing.assert_array_equal(fused, ref)
    assert (fused > 0).sum() == np.unique(proj.pixel_index[proj.in_image]).size
