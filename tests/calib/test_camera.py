import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fusionloc.calib.camera import CameraModel, pinhole
from fusionloc.errors import InputError

seeds = st.integers(0, 2**31 - 1)


def random_camera(rng: np.random.Generator, model: str) -> CameraModel:
    K = np.array([[rng.uniform(300, 1200), rng.uniform(-1, 1), rng.uniform(300, 700)],
                  [0.0, rng.uniform(300, 1200), rng.uniform(200, 400)], [0.0, 0.0, 1.0]])
    if model == "pinhole":
        K[0, 1] = 0.0  # cv2.projectPoints has no skew term
        dist = np.array([rng.uniform(-0.3, 0.1), rng.uniform(-0.05, 0.1), rng.uniform(-2e-3, 2e-3),
                         rng.uniform(-2e-3, 2e-3), rng.uniform(-0.02, 0.02)])
    else:
        dist = rng.uniform(-0.05, 0.05, 4)
    return CameraModel(model, 1280, 720, K, dist)


def random_points(rng: np.random.Generator, n: int, half_fov: float) -> np.ndarray:
    xy = rng.uniform(-half_fov, half_fov, (n, 2))
    z = rng.uniform(0.5, 50, n)
    return np.column_stack([xy * z[:, None], z])


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_plumb_bob_matches_opencv(seed):
    rng = np.random.default_rng(seed)
    cam = random_camera(rng, "pinhole")
    P = random_points(rng, 200, 0.8)
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), cam.K, cam.distortion)
    uv = cam.project(P)
    one_to_one = np.hypot(P[:, 0], P[:, 1]) / P[:, 2] < np.sqrt(cam.max_valid_r2)
    np.testing.assert_allclose(uv[one_to_one], ref.reshape(-1, 2)[one_to_one], atol=1e-6)
    assert np.isnan(uv[~one_to_one]).all()  # folded back by the distortion: no valid pixel


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_fisheye_matches_opencv(seed):
    rng = np.random.default_rng(seed)
    cam = random_camera(rng, "fisheye")
    P = random_points(rng, 200, 1.5)
    ref, _ = cv2.fisheye.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.distortion,
                                       alpha=cam.K[0, 1] / cam.K[0, 0])
    uv = cam.project(P)
    one_to_one = np.hypot(P[:, 0], P[:, 1]) / P[:, 2] < np.sqrt(cam.max_valid_r2)
    np.testing.assert_allclose(uv[one_to_one], ref.reshape(-1, 2)[one_to_one], atol=1e-6)
    assert np.isnan(uv[~one_to_one]).all()


@settings(max_examples=40, deadline=None)
@given(seeds, st.sampled_from(["pinhole", "fisheye"]))
def test_unproject_inverts_project(seed, model):
    rng = np.random.default_rng(seed)
    cam = random_camera(rng, model)
    P = random_points(rng, 200, 0.7)
    if model == "pinhole":  # only where the radial distortion is one-to-one can it be inverted
        P = P[np.hypot(P[:, 0], P[:, 1]) / P[:, 2] < 0.98 * np.sqrt(cam.max_valid_r2)]
    rays = cam.unproject(cam.project(P))
    np.testing.assert_allclose(rays, P / np.linalg.norm(P, axis=1, keepdims=True), atol=1e-8)


def test_points_behind_camera_are_nan():
    cam = pinhole(640, 480, 500, 500, 320, 240)
    uv = cam.project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]))
    assert np.isnan(uv[0]).all() and np.allclose(uv[1], [320, 240])


def test_undistort_image_moves_features_to_pinhole_positions():
    cam = CameraModel("pinhole", 320, 240, np.array([[250.0, 0, 160], [0, 250, 120], [0, 0, 1]]),
                      np.array([-0.25, 0.05, 0.0, 0.0, 0.0]))
    P = np.array([[0.45, 0.3, 1.0]])
    u, v = np.round(cam.project(P)[0]).astype(int)
    img = np.zeros((240, 320), np.uint8)
    cv2.circle(img, (int(u), int(v)), 3, 255, -1)
    und = cam.undistort_image(img)
    ys, xs = np.nonzero(und > 128)
    expected = cam.undistorted().project(P)[0]
    assert abs(xs.mean() - expected[0]) < 1.0 and abs(ys.mean() - expected[1]) < 1.0


def test_undistort_image_leaves_folded_pixels_empty():
    cam = pinhole(320, 240, 150, 150, 159.5, 119.5, (-0.6, 0.0, 0.0, 0.0, 0.0))  # folds at r = 0.745
    und = cam.undistort_image(np.full((240, 320), 255, np.uint8), cv2.INTER_NEAREST)
    u, v = np.meshgrid(np.arange(320.0), np.arange(240.0))
    r2 = ((u - 159.5) ** 2 + (v - 119.5) ** 2) / 150.0**2
    beyond = r2 >= cam.max_valid_r2
    assert beyond.sum() > 1000 and np.all(und[beyond] == 0)
    # inside the fold every pixel has its source in the image
    assert np.all(und[r2 < 0.9 * cam.max_valid_r2] == 255)


def test_scaled_camera_keeps_pixel_centres():
    cam = pinhole(1280, 720, 700, 700, 639.5, 359.5)
    half = cam.scaled(640, 360)
    P = np.array([[0.3, -0.2, 4.0]])
    np.testing.assert_allclose((cam.project(P) + 0.5) / 2 - 0.5, half.project(P), atol=1e-9)


def test_invalid_intrinsics_are_named():
    with pytest.raises(InputError, match="camera K"):
        CameraModel("pinhole", 640, 480, np.eye(3) * [-1, 1, 1])
    with pytest.raises(InputError, match="fisheye expects 4"):
        CameraModel("fisheye", 640, 480, np.eye(3), np.zeros(5))
    with pytest.raises(InputError, match="camera model"):
        CameraModel("orthographic", 640, 480, np.eye(3))  # type: ignore[arg-type]
    with pytest.raises(InputError, match="image: expected 640x480"):
        pinhole(640, 480, 500, 500, 320, 240, (0.1, 0, 0, 0, 0)).undistort_image(np.zeros((10, 10), np.uint8))


def test_strong_distortion_folds_and_folded_points_are_invalid():
    rng = np.random.default_rng(382)  # k1 = -0.28, k3 = -0.013: the slope of r (1 + k1 r^2 + ...) ends at 0.967
    cam = random_camera(rng, "pinhole")
    r_fold = np.sqrt(cam.max_valid_r2)
    r = np.linspace(0.0, 1.2, 12001)
    k1, k2, _, _, k3 = cam.distortion
    slope = 1 + 3 * k1 * r**2 + 5 * k2 * r**4 + 7 * k3 * r**6
    assert abs(r_fold - r[np.flatnonzero(slope <= 0)[0]]) < 2e-4
    inside = np.array([[0.94, 0.0, 1.0], [0.0, 0.9, 1.0], [0.6, 0.6, 1.0]])
    rays = cam.unproject(cam.project(inside))
    np.testing.assert_allclose(rays, inside / np.linalg.norm(inside, axis=1, keepdims=True), atol=1e-8)
    beyond = np.array([[1.05, 0.0, 1.0], [0.0, -2.0, 1.0]])
    assert np.isnan(cam.project(beyond)).all()
    assert pinhole(640, 480, 500, 500, 320, 240, (-0.37, 0.2, 0.0, 0.0, 0.0)).max_valid_r2 == np.inf  # KITTI-like
    fisheye = CameraModel("fisheye", 640, 480, cam.K, np.array([0.05, -0.05, 0.02, -0.03]))
    assert np.isfinite(fisheye.max_valid_r2) and np.isnan(fisheye.project(np.array([[3.0, 0.0, 1.0]]))).all()
