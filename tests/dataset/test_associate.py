"""Streaming scan-image association by header stamp, against brute force."""

from __future__ import annotations

import numpy as np
import pytest

from fusionloc.dataset.associate import StreamAssociator
from fusionloc.errors import InputError

MS = 1_000_000


def _stream(scans, images, **kwargs):
    """Feed stamps in time order (a scan before an image at the same stamp); return pairs and skips."""
    assoc = StreamAssociator(**kwargs)
    events = sorted([(int(s), 0, k) for k, s in enumerate(scans)] + [(int(s), 1, k) for k, s in enumerate(images)])
    pairs = []
    for stamp, kind, k in events:
        pairs += assoc.add_scan(stamp, ("scan", k)) if kind == 0 else assoc.add_image(stamp, ("image", k))
    pairs += assoc.finish()
    return pairs, dict(assoc.skipped), assoc


def test_one_sample_per_scan_nearest_image():
    rng = np.random.default_rng(0)
    scans = np.arange(40) * 100 * MS + rng.integers(-2 * MS, 2 * MS, 40)
    images = np.arange(120) * 33 * MS + 5 * MS
    pairs, skipped, assoc = _stream(scans, images)
    assert assoc.tolerance_ns == int(np.median(np.diff(scans[:5]))) // 2
    assert len(pairs) == 40 and skipped == {}
    for p in pairs:
        k = p.scan[1]
        assert p.scan_stamp_ns == scans[k] and p.image_stamp_ns == images[p.image[1]]
        assert abs(p.image_stamp_ns - scans[k]) == np.abs(images - scans[k]).min()  # brute-force nearest
    assert len({p.image[1] for p in pairs}) == 40


def test_tolerance_and_images_used_once():
    scans = np.array([0, 100, 200, 300, 310, 400]) * MS
    images = np.array([2, 205, 306, 391]) * MS
    pairs, skipped, _ = _stream(scans, images, tolerance_ns=20 * MS)
    got = [(p.scan[1], p.image[1]) for p in pairs]
    # scan 4 (310) is nearer to image 2 (306) than scan 3 is, but scan 3 decides first and takes it
    assert got == [(0, 0), (2, 1), (3, 2), (5, 3)]
    assert skipped == {"no_image_within_tolerance": 2}


def test_sample_on_camera_reuses_scans():
    scans = np.array([0, 100, 200, 300]) * MS
    images = np.array([10, 40, 90, 160, 210, 500]) * MS
    pairs, skipped, _ = _stream(scans, images, sample_on="camera", tolerance_ns=30 * MS)
    assert [(p.image[1], p.scan[1]) for p in pairs] == [(0, 0), (2, 1), (4, 2)]
    assert skipped == {"no_scan_within_tolerance": 3}


def test_buffers_stay_bounded():
    assoc = StreamAssociator(tolerance_ns=50 * MS)
    for k in range(2000):
        assoc.add_scan(k * 100 * MS, k)
        for j in range(3):
            assoc.add_image(k * 100 * MS + j * 33 * MS + 3 * MS, (k, j))
    assert len(assoc._primary) <= 1 and len(assoc._partner) <= 4


def test_bad_input():
    with pytest.raises(InputError, match="sample_on"):
        StreamAssociator(sample_on="both")  # type: ignore[arg-type]
    one = StreamAssociator()
    one.add_scan(0, None)
    with pytest.raises(InputError, match="at least 2 scans"):
        one.finish()
    same = StreamAssociator()
    with pytest.raises(InputError, match="repeated stamps"):
        for _ in range(5):
            same.add_scan(7, None)
    assert StreamAssociator().finish() == []


def test_batch_form_equals_the_stream():
    from fusionloc.dataset.associate import associate, scan_period_ns

    rng = np.random.default_rng(3)
    scans = np.arange(30) * 100 * MS + rng.integers(-3 * MS, 3 * MS, 30)
    images = np.sort(rng.integers(0, 3000 * MS, 70))
    tol = scan_period_ns(scans) // 2
    for mode in ("lidar", "camera"):
        batch = associate(scans, images, tol, mode)
        pairs, skipped, _ = _stream(scans, images, sample_on=mode, tolerance_ns=tol)
        assert batch.skipped == skipped
        want = sorted((images[p.image[1]], p.scan[1], p.image[1]) for p in pairs)
        assert [(int(images[i]), int(s), int(i)) for s, i in zip(batch.scan_index, batch.image_index,
                                                                 strict=True)] == want
    assert len(associate(np.zeros(0), np.zeros(0), 10)) == 0
