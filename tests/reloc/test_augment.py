"""Colour jitter, random shadows, RGB dropout and random erasing: identities, ranges, reproducibility, and
the range channel untouched by all but random erasing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from train_fixtures import write_tiny_dataset

from fusionloc.errors import TrainingError
from fusionloc.reloc.augment import (
    ERASE_AREA_FRACTION,
    ERASE_ASPECT,
    SHADOW_LOG_GAIN,
    Augmentation,
    colour_matrix,
    erased_rectangle,
    hue_rotation,
    shadow_gain,
)
from fusionloc.reloc.data import PoseDataset, compute_normalization


def _image(rng: np.random.Generator, channels: int = 4) -> np.ndarray:
    image = rng.uniform(0.0, 1.0, (16, 20, channels)).astype(np.float32)
    if channels == 4:
        image[..., 3] = rng.uniform(0.0, 60.0, (16, 20))  # range in m
    return image


def test_hue_rotation_is_a_rotation_that_keeps_grey() -> None:
    R = hue_rotation(0.7)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R @ np.ones(3), np.ones(3), atol=1e-12)
    assert not np.allclose(R @ np.array([1.0, 0.0, 0.0]), [1.0, 0.0, 0.0])


def test_zero_strength_is_the_identity() -> None:
    M, contrast = colour_matrix(0.0, np.random.default_rng(1))
    np.testing.assert_allclose(M, np.eye(3), atol=1e-12)
    assert contrast == 1.0
    image = _image(np.random.default_rng(2))
    out = Augmentation(color_jitter=0.0).apply(image, np.random.default_rng(3), np.zeros(4, np.float32))
    np.testing.assert_array_equal(out, image)


def test_jitter_changes_colour_within_range_and_keeps_range_channel() -> None:
    image = _image(np.random.default_rng(4))
    aug = Augmentation(color_jitter=0.8)
    outs = [aug.apply(image, np.random.default_rng(s), np.zeros(4, np.float32)) for s in range(8)]
    for out in outs:
        assert out.dtype == np.float32 and out.shape == image.shape
        assert out[..., :3].min() >= 0.0 and out[..., :3].max() <= 1.0
        np.testing.assert_array_equal(out[..., 3], image[..., 3])
    channel_means = np.array([out[..., :3].mean(axis=(0, 1)) for out in outs])
    assert channel_means.std(axis=0).min() > 0.01  # the colour of the light varies between draws
    again = aug.apply(image, np.random.default_rng(5), np.zeros(4, np.float32))
    np.testing.assert_array_equal(again, outs[5])  # same generator state, same map


def test_rgb_dropout_replaces_colour_by_the_mean_only_for_rgbd() -> None:
    mean = np.array([0.2, 0.3, 0.4, 9.0], np.float32)
    image = _image(np.random.default_rng(6))
    out = Augmentation(rgb_dropout=1.0).apply(image, np.random.default_rng(0), mean)
    np.testing.assert_array_equal(out[..., :3], np.broadcast_to(mean[:3], image[..., :3].shape))
    np.testing.assert_array_equal(out[..., 3], image[..., 3])
    rgb = _image(np.random.default_rng(7), channels=3)
    np.testing.assert_array_equal(Augmentation(rgb_dropout=1.0).apply(rgb, np.random.default_rng(0), mean[:3]), rgb)
    kept = [Augmentation(rgb_dropout=0.3).apply(image, np.random.default_rng(s), mean) for s in range(200)]
    dropped = np.mean([np.array_equal(k[..., :3], np.broadcast_to(mean[:3], k[..., :3].shape)) for k in kept])
    assert 0.2 < dropped < 0.4


def test_shadows_scale_polygons_of_the_colour_only() -> None:
    image = _image(np.random.default_rng(8))
    image[..., :3] = 0.5
    gains = []
    for s in range(20):
        gain = shadow_gain(image.shape[:2], np.random.default_rng(s))
        assert gain.shape == (16, 20, 1) and gain.dtype == np.float32
        lo, hi = np.exp(SHADOW_MAX_LOG_SPAN)
        assert lo <= gain.min() and gain.max() <= hi
        gains.append(gain)
        out = Augmentation(shadows=1.0).apply(image, np.random.default_rng(s), np.zeros(4, np.float32))
        np.testing.assert_array_equal(out[..., 3], image[..., 3])
        # a shadow has one gain per region: all three channels scale alike, clipped to [0, 1]
        np.testing.assert_allclose(out[..., 0], out[..., 2])
        assert out[..., :3].min() >= 0.0 and out[..., :3].max() <= 1.0
    changed = np.mean([np.mean(g != 1.0) for g in gains])
    assert 0.05 < changed < 0.95          # polygons cover part of the image, not all of it
    np.testing.assert_array_equal(shadow_gain((16, 20), np.random.default_rng(3)), gains[3])
    kept = [Augmentation(shadows=0.25).apply(image, np.random.default_rng(s), np.zeros(4, np.float32))
            for s in range(200)]
    assert 0.15 < np.mean([not np.array_equal(k, image) for k in kept]) < 0.35


def test_erased_rectangles_follow_the_drawn_area_and_aspect_and_fit_the_sample() -> None:
    height, width = 64, 64
    areas, aspects = [], []
    for s in range(400):
        rows, cols = erased_rectangle((height, width), np.random.default_rng(s))
        assert 0 <= rows.start < rows.stop <= height and 0 <= cols.start < cols.stop <= width
        h, w = rows.stop - rows.start, cols.stop - cols.start
        areas.append(h * w / (height * width))
        aspects.append(h / w)
    # rounding to whole pixels and clipping to the sample widen the drawn ranges a little
    assert ERASE_AREA_FRACTION[0] * 0.8 <= min(areas) and max(areas) <= ERASE_AREA_FRACTION[1] * 1.2
    assert abs(np.median(areas) - np.mean(ERASE_AREA_FRACTION)) < 0.04
    assert ERASE_ASPECT[0] * 0.8 <= min(aspects) and max(aspects) <= ERASE_ASPECT[1] * 1.25
    assert abs(np.median(np.log(aspects))) < 0.15  # log-uniform about 1: as many tall as wide
    tops = [erased_rectangle((height, width), np.random.default_rng(s))[0].start for s in range(400)]
    assert np.mean(tops) > 5 and max(tops) > height / 2  # placed all over the sample, not at one corner


def test_random_erasing_blanks_one_rectangle_to_the_mean_colour_and_no_return() -> None:
    mean = np.array([0.2, 0.3, 0.4, 9.0], np.float32)
    image = _image(np.random.default_rng(9))
    image[..., 3] += 1.0  # every pixel of the sample has a return
    for s in range(20):
        out = Augmentation(random_erasing=1.0).apply(image, np.random.default_rng(s), mean)
        erased = out[..., 3] == 0.0
        rows, cols = np.nonzero(erased)
        box = np.zeros_like(erased)
        box[rows.min():rows.max() + 1, cols.min():cols.max() + 1] = True
        np.testing.assert_array_equal(erased, box)  # one axis-aligned rectangle
        np.testing.assert_array_equal(out[erased, :3], np.broadcast_to(mean[:3], (int(erased.sum()), 3)))
        np.testing.assert_array_equal(out[~erased], image[~erased])  # the rest untouched
    rgb = _image(np.random.default_rng(10), channels=3)
    out = Augmentation(random_erasing=1.0).apply(rgb, np.random.default_rng(0), mean[:3])
    assert 0 < np.mean(np.all(out == mean[:3], axis=2)) < 1  # an rgb sample loses colour only
    kept = [Augmentation(random_erasing=0.25).apply(image, np.random.default_rng(s), mean) for s in range(200)]
    assert 0.15 < np.mean([not np.array_equal(k, image) for k in kept]) < 0.35


SHADOW_MAX_LOG_SPAN = (3 * SHADOW_LOG_GAIN[0], 3 * SHADOW_LOG_GAIN[1])   # up to three polygons overlap


@pytest.mark.parametrize("field,value", [("color_jitter", 1.5), ("rgb_dropout", -0.1), ("shadows", 2.0),
                                         ("random_erasing", 1.1)])
def test_out_of_range_options_are_refused(field: str, value: float) -> None:
    with pytest.raises(TrainingError, match=field):
        Augmentation(**{field: value})


def test_dataset_augments_training_samples_only(tmp_path: Path) -> None:
    root = write_tiny_dataset(tmp_path / "ds", {"train": 4, "val": 2})
    norm = compute_normalization(root, "train", "rgbd", (80, 64))
    aug = Augmentation(color_jitter=0.5, rgb_dropout=0.0)
    plain = PoseDataset(root, "train", "rgbd", (80, 64), 64, norm, True, seed=3)
    jittered = PoseDataset(root, "train", "rgbd", (80, 64), 64, norm, True, seed=3, augment=aug)
    image_plain, xyz_plain, _ = plain[1]
    image_jit, xyz_jit, _ = jittered[1]
    assert not torch.equal(image_plain[:3], image_jit[:3])
    assert torch.equal(image_plain[3], image_jit[3]) and torch.equal(xyz_plain, xyz_jit)
    assert torch.equal(image_jit, jittered[1][0])  # seeded by (seed, epoch, index)
    val_plain = PoseDataset(root, "val", "rgbd", (80, 64), 64, norm, False)
    val_aug = PoseDataset(root, "val", "rgbd", (80, 64), 64, norm, False, augment=aug)
    assert torch.equal(val_plain[0][0], val_aug[0][0])
