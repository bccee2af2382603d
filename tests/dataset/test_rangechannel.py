"""Range channel against a brute-force nearest-return renderer, and the densify fill."""

from __future__ import annotations

import numpy as np
import pytest
from range_reference import brute_force_mm

from fusionloc.calib.camera import CameraModel, pinhole
from fusionloc.calib.projection import lidar_range_image
from fusionloc.calib.transforms import from_rotvec
from fusionloc.dataset.rangechannel import densify_mm, range_channel_mm
from fusionloc.errors import InputError

R_CAM_LIDAR = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])


@pytest.mark.parametrize("mode", ["euclidean", "z"])
@pytest.mark.parametrize("model", ["pinhole", "fisheye"])
def test_matches_brute_force(mode, model):
    rng = np.random.default_rng(7)
    if model == "pinhole":
        camera = pinhole(120, 90, 90, 92, 61.3, 44.2, (-0.1, 0.02, 0.001, -0.002, 0.0))
    else:
        camera = CameraModel("fisheye", 120, 90, np.array([[60.0, 0, 60], [0, 60, 45], [0, 0, 1]]),
                             np.array([0.02, -0.01, 0.002, 0.0]))
    T = from_rotvec([0.03, -0.02, 0.05], [0.1, -0.05, 0.2]) @ R_CAM_LIDAR
    points = np.c_[rng.uniform(0.5, 30, 6000), rng.uniform(-15, 15, 6000), rng.uniform(-5, 5, 6000)]
    points = np.r_[points, -points[:500]]  # some behind the camera
    for size in ((120, 90), (47, 31), (200, 150)):
        got = range_channel_mm(points, T, camera, size, mode)
        want = brute_force_mm(points, T, camera, size, mode)
        assert got.dtype == np.uint16 and got.shape == (size[1], size[0])
        np.testing.assert_array_equal(got > 0, want > 0)
        assert np.abs(got.astype(np.int64) - want).max() <= 1  # float32 z-buffer rounding


def test_full_resolution_equals_projection_module():
    rng = np.random.default_rng(8)
    camera = pinhole(64, 48, 50, 50, 31.5, 23.5, (-0.2, 0.05, 0.0, 0.0, 0.0))
    points = np.c_[rng.uniform(0.5, 20, 3000), rng.uniform(-8, 8, 3000), rng.uniform(-4, 4, 3000)]
    ours = range_channel_mm(points, R_CAM_LIDAR, camera, camera.size)
    full_m = lidar_range_image(points, R_CAM_LIDAR, camera)
    np.testing.assert_array_equal(ours, np.rint(full_m.astype(np.float64) * 1000).astype(np.uint16))


def test_nearest_return_wins_and_far_returns_are_left_out():
    camera = pinhole(6, 4, 10, 10, 2.5, 1.5)
    # three points straight ahead (same stored pixel of a 3x2 image) and one beyond 65.535 m
    points = np.array([[5.0, 0.0, 0.0], [3.0, 0.0, 0.0], [4.0, 0.0, 0.0], [70.0, 0.4, 0.0]])
    out = range_channel_mm(points, R_CAM_LIDAR, camera, (3, 2))
    assert out.max() == 3000 and (out > 0).sum() == 1


def test_densify_fills_only_empty_pixels():
    img = np.zeros((7, 7), np.uint16)
    img[3, 3] = 1000
    img[3, 5] = 500
    dense = densify_mm(img)
    assert dense[3, 3] == 1000 and dense[3, 5] == 500  # returns kept
    assert dense[3, 4] == 500 and dense[1, 1] == 1000 and dense[0, 0] == 0  # nearest within 5x5, else empty


def test_bad_shapes():
    with pytest.raises(InputError, match="points_lidar"):
        range_channel_mm(np.zeros((5, 2)), np.eye(4), pinhole(10, 10, 5, 5, 5, 5), (10, 10))
