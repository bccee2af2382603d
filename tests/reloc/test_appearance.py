"""The appearance gate: colour statistics of a season against the training season's."""

import numpy as np
import pytest

from fusionloc.errors import TrainingError
from fusionloc.reloc.appearance import AppearanceModel, colour_features


def season_images(rng: np.random.Generator, n: int, ground_rgb: tuple[float, float, float],
                  sky_rgb: tuple[float, float, float]) -> list[np.ndarray]:
    """``n`` images (32,48,4) of a sky over a ground, with random light (a gain of ±15 %) and pixel noise."""
    images = []
    for _ in range(n):
        image = np.zeros((32, 48, 4), np.float32)
        horizon = int(rng.integers(10, 16))
        image[:horizon, :, :3] = sky_rgb
        image[horizon:, :, :3] = ground_rgb
        image[..., :3] *= rng.uniform(0.85, 1.15)
        image[..., :3] += rng.normal(0.0, 6.0, (32, 48, 3))
        image[..., 3] = rng.uniform(1.0, 50.0)  # range: not a colour statistic
        images.append(image)
    return images


def features(images: list[np.ndarray]) -> np.ndarray:
    return np.stack([colour_features(im) for im in images])


def test_colour_features_are_quarter_means_and_stds() -> None:
    image = np.zeros((4, 6, 4), np.float32)
    image[:2, :3, 0] = 10.0   # top-left quarter, red
    image[2:, 3:, 2] = 30.0   # bottom-right quarter, blue
    image[..., 3] = 99.0
    f = colour_features(image)
    assert f.shape == (15,)
    np.testing.assert_allclose(f[0:3], [10.0, 0.0, 0.0])    # top-left
    np.testing.assert_allclose(f[3:9], 0.0)                # top-right, bottom-left
    np.testing.assert_allclose(f[9:12], [0.0, 0.0, 30.0])   # bottom-right
    np.testing.assert_allclose(f[12:], [np.std([10.0] * 6 + [0.0] * 18), 0.0, np.std([30.0] * 6 + [0.0] * 18)])


def test_another_season_is_unfamiliar_and_the_training_one_familiar() -> None:
    rng = np.random.default_rng(3)
    summer = dict(ground_rgb=(70.0, 140.0, 60.0), sky_rgb=(150.0, 190.0, 230.0))
    train = features(season_images(rng, 400, **summer))
    model = AppearanceModel.fit(train)
    # another drive of the training season: nearly every frame is within the training frames' range
    assert model.familiar(features(season_images(rng, 200, **summer))).mean() >= 0.97
    # autumn foliage and a snowy ground under a grey sky: none is
    autumn = features(season_images(rng, 100, ground_rgb=(150.0, 100.0, 50.0), sky_rgb=(150.0, 190.0, 230.0)))
    winter = features(season_images(rng, 100, ground_rgb=(225.0, 225.0, 230.0), sky_rgb=(170.0, 170.0, 175.0)))
    assert not model.familiar(autumn).any()
    assert not model.familiar(winter).any()
    # the threshold is the largest distance of a training frame from the others: every training frame
    # passes, and it is what a direct leave-one-out fit gives
    assert model.familiar(train).all()
    loo = []
    for i in range(len(train)):
        rest = AppearanceModel.fit(np.delete(train, i, axis=0))
        loo.append(rest.distance2(train[i])[0])
    assert model.max_train_d2 == pytest.approx(max(loo), rel=1e-3)


def test_bad_inputs() -> None:
    with pytest.raises(TrainingError, match="expected an image"):
        colour_features(np.zeros((8, 8), np.float32))
    with pytest.raises(TrainingError, match="more frames than its 15 statistics"):
        AppearanceModel.fit(np.zeros((10, 15)))
    with pytest.raises(TrainingError, match="all finite"):
        AppearanceModel.fit(np.full((40, 15), np.nan))
