"""Scan-image association by header stamp."""

from __future__ import annotations

import numpy as np
import pytest

from fusionloc.dataset.associate import associate, scan_period_ns
from fusionloc.errors import InputError

MS = 1_000_000


def test_one_sample_per_scan_nearest_image():
    scans = np.arange(10) * 100 * MS
    images = np.arange(30) * 33 * MS + 5 * MS
    pairs = associate(scans, images, 50 * MS)
    assert len(pairs) == 10
    dt = np.abs(images[pairs.image_index] - scans[pairs.scan_index])
    brute = np.abs(images[None, :] - scans[:, None]).min(axis=1)
    np.testing.assert_array_equal(dt, brute[pairs.scan_index])
    assert pairs.skipped == {}


def test_tolerance_and_shared_images_are_counted():
    scans = np.array([0, 100, 200, 300, 310]) * MS
    images = np.array([2, 205, 306]) * MS
    pairs = associate(scans, images, 20 * MS)
    np.testing.assert_array_equal(pairs.scan_index, [0, 2, 4])
    np.testing.assert_array_equal(pairs.image_index, [0, 1, 2])
    assert pairs.skipped == {"no_image_within_tolerance": 1, "image_taken_by_nearer_scan": 1}


def test_sample_on_camera_and_unsorted_input():
    scans = np.array([300, 0, 100, 200]) * MS
    images = np.array([90, 10, 500, 210]) * MS
    pairs = associate(scans, images, 30 * MS, sample_on="camera")
    np.testing.assert_array_equal(pairs.image_index, [1, 0, 3])  # sorted by image stamp
    np.testing.assert_array_equal(pairs.scan_index, [1, 2, 3])
    assert pairs.skipped == {"no_scan_within_tolerance": 1}


def test_empty_and_bad_input():
    pairs = associate(np.array([0, 100]), np.zeros(0), 10)
    assert len(pairs) == 0 and pairs.skipped == {"no_image_within_tolerance": 2}
    with pytest.raises(InputError, match="sample_on"):
        associate([0], [0], 1, sample_on="both")  # type: ignore[arg-type]
    assert scan_period_ns([0, 100, 200, 310]) == 100
    with pytest.raises(InputError, match="at least 2 scans"):
        scan_period_ns([5])
    with pytest.raises(InputError, match="repeated stamps"):
        scan_period_ns([5, 5, 5])
