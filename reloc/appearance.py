"""Whether a camera image looks like the training season.

A query's colour statistics (per channel: the mean of each quarter of the centre crop and the
standard deviation over the crop, 15 values) are compared with their distribution over the training
frames by the squared Mahalanobis distance d² = (f - μ)ᵀ Σ⁻¹ (f - μ). An image farther than any
training frame lies from the others (another season's foliage, ground or light) is *unfamiliar*: a gated query
(``eval-reloc --gated``, ``relocalize --gated``) gives the rgbd network its range channel alone for
it, as a range-only query does, and its colour otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusionloc.errors import TrainingError

Array = NDArray[np.float64]
# Tikhonov term of the covariance, relative to its mean eigenvalue: keeps Σ invertible when a
# statistic barely varies over the training frames (a constant sky)
RIDGE = 1e-6


def colour_features(image_hwc: NDArray[np.floating]) -> Array:
    """(15,) statistics of the colour channels (the first 3) of one image (H,W,C): the mean of each
    channel over the 4 quarters of the image (row-major), then each channel's standard deviation."""
    image = np.asarray(image_hwc, dtype=np.float64)
    if image.ndim != 3 or image.shape[2] < 3 or min(image.shape[:2]) < 2:
        raise TrainingError(f"colour features: expected an image (H,W,C) with H, W >= 2 and C >= 3, got {image.shape}")
    rgb = image[..., :3]
    half_h, half_w = rgb.shape[0] // 2, rgb.shape[1] // 2
    quarters = [rgb[rows, cols].mean(axis=(0, 1)) for rows in (slice(0, half_h), slice(half_h, None))
                for cols in (slice(0, half_w), slice(half_w, None))]
    return np.concatenate([*quarters, rgb.std(axis=(0, 1))])


@dataclass(frozen=True)
class AppearanceModel:
    """The training frames' colour statistics: mean (F,), precision Σ⁻¹ (F,F) and the largest squared
    distance of a training frame from the others, beyond which a query is unfamiliar."""

    mean: Array
    precision: Array
    max_train_d2: float

    @classmethod
    def fit(cls, features: Array, source: str = "training frames") -> AppearanceModel:
        """The model of ``features`` (N,F), one row per training frame."""
        f = np.asarray(features, dtype=np.float64)
        if f.ndim != 2 or len(f) <= f.shape[1] or not np.all(np.isfinite(f)):
            raise TrainingError(f"{source}: the appearance model needs more frames than its {f.shape[-1]} "
                                f"statistics, all finite; got an array of shape {f.shape}")
        n = len(f)
        mean = f.mean(axis=0)
        cov = np.cov(f, rowvar=False)
        cov += RIDGE * max(float(np.trace(cov)) / len(cov), 1e-12) * np.eye(len(cov))
        model = cls(mean, np.asarray(np.linalg.inv(cov), dtype=np.float64), 0.0)
        # each training frame's distance from the other N-1 (their mean and covariance): with D² its
        # distance from all N and a = D²/(N-1), c = N/(N-1), it is c²(N-2) a / (1 - c a) (the
        # Sherman-Morrison update of the covariance without the frame); a new frame of the season is
        # as far as these, not as the in-sample D², which cannot exceed (N-1)²/N
        a = model.distance2(f) / (n - 1)
        c = n / (n - 1)
        loo_d2 = c * c * (n - 2) * a / np.maximum(1.0 - c * a, 1e-12)
        return cls(mean, model.precision, float(loo_d2.max()))

    def distance2(self, features: Array) -> Array:
        """Squared Mahalanobis distance (N,) of each row of ``features`` (N,F) from the training mean."""
        delta = np.atleast_2d(np.asarray(features, dtype=np.float64)) - self.mean
        return np.einsum("ni,ij,nj->n", delta, self.precision, delta)

    def familiar(self, features: Array) -> NDArray[np.bool_]:
        """(N,) True where a frame is within the training frames' largest distance."""
        return self.distance2(features) <= self.max_train_d2
