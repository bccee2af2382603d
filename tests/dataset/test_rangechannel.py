"""Range channel against a brute-force nearest-return renderer, and the densify fill."""

from __future__ import annotations

import numpy as np
import pytest
from range_reference import brute_force_mm

from fusionloc.calib.camera import CameraModel, pinhole
from fusionloc.calib.transforms import from_rotvec
from fusionloc.dataset.rangechannel import densify_mm, downsample_nearest_mm, range_channel_mm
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


def test_downsampling_keeps_nearest_and_never_averages_empty():
    full = np.zeros((4, 6), np.float32)
    full[0, 0] = 5.0
    full[1, 1] = 3.0  # same stored pixel as (0,0): the nearer one wins
    full[3, 5] = 70.0  # beyond uint16 millimetres: left out
    out = downsample_nearest_mm(full, (3, 2))
    np.testing.assert_array_equal(out, [[3000, 0, 0], [0, 0, 0]])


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
