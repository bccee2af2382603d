"""Training-time augmentation for appearance change between recordings (light, season).

Four independent options, all off by default (the paper trains with random crops only):

* colour jitter of strength ``s``: the RGB values of a sample go through one random affine colour
  map ``x' = c·(M·x − m) + m`` clipped to [0, 1], where ``M = b · H(θ) · S(a) · diag(g)`` combines
  per-channel white-balance gains ``g_k = exp(U(−s/2, s/2))`` (the colour of the light), a
  brightness gain ``b = exp(U(−s, s))``, a saturation blend ``S(a) = a·I + (1 − a)·1·wᵀ`` with the
  Rec. 601 luma weights ``w`` and ``a ~ U(1 − s, 1 + s)``, a hue rotation ``H(θ)`` about the grey
  axis by ``θ ~ U(−s·30°, s·30°)``, and a contrast ``c ~ U(1 − s, 1 + s)`` about the mean grey ``m``;
* random shadows with probability ``p_s``: one to three random convex polygons of the sample are
  darkened or brightened by a factor ``f = exp(U(−1, 0.4))`` (sun and shadow move with the time of
  day and the season, so a shadow edge of the training drive is no landmark);
* RGB dropout with probability ``p``: an RGB-D sample's colour channels are replaced by the
  training mean colour, so the network must also localise from range alone (modality dropout,
  Neverova et al. 2015, "ModDrop");
* random erasing with probability ``p_e`` (Zhong et al. 2017): one rectangle of area fraction
  ``U(0.02, 0.4)`` and aspect ratio (height / width) ``exp(U(ln 0.3, ln 1/0.3))`` at a uniform position
  loses its content, the colour becoming the training mean and the range "no return" (0), as where
  a crown, a parked car or a passer-by of the training drive is missing in another recording.

All act on (H,W,C) float32 images before normalisation (RGB in [0, 1], range in metres, which is
changed only by random erasing) and draw from the sample's generator, so training stays reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from fusionloc.errors import TrainingError

LUMA_WEIGHTS = np.array([0.299, 0.587, 0.114])  # Rec. 601
MAX_HUE_RAD = np.radians(30.0)


def hue_rotation(theta_rad: float) -> NDArray[np.float64]:
    """3x3 rotation by ``theta_rad`` about the grey axis (1,1,1)/sqrt(3) (Rodrigues' formula)."""
    k = np.ones(3) / np.sqrt(3.0)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta_rad) * K + (1.0 - np.cos(theta_rad)) * (K @ K)


def colour_matrix(strength: float, rng: np.random.Generator) -> tuple[NDArray[np.float64], float]:
    """(M (3,3), contrast c) of one random colour map of the given strength."""
    s = strength
    gains = np.exp(rng.uniform(-s / 2, s / 2, 3))
    brightness = np.exp(rng.uniform(-s, s))
    a = rng.uniform(1 - s, 1 + s)
    saturation = a * np.eye(3) + (1 - a) * np.outer(np.ones(3), LUMA_WEIGHTS)
    hue = hue_rotation(rng.uniform(-s, s) * MAX_HUE_RAD)
    contrast = rng.uniform(1 - s, 1 + s)
    return brightness * hue @ saturation @ np.diag(gains), float(contrast)


def blank_colour(image_hwc: NDArray[np.float32], mean_rgb: NDArray[np.float32]) -> None:
    """Replace the colour channels of an image (H,W,3 or 4) by ``mean_rgb`` (3,) in place: the image
    as RGB dropout shows it in training, and as a range-only query (``--range-only``) sees it; on a
    rectangle of a sample, what random erasing leaves of its colour."""
    image_hwc[..., :3] = mean_rgb[:3]


ERASE_AREA_FRACTION = (0.02, 0.4)  # Zhong et al. 2017, "Random Erasing Data Augmentation"
ERASE_ASPECT = (0.3, 1.0 / 0.3)  # height / width
SHADOW_LOG_GAIN = (-1.0, 0.4)   # range of log f for a shadow (f < 1) or sun patch (f > 1)
SHADOW_MAX_POLYGONS = 3


def shadow_gain(shape_hw: tuple[int, int], rng: np.random.Generator) -> NDArray[np.float32]:
    """(H,W,1) multiplicative gain of one to SHADOW_MAX_POLYGONS random convex polygons: the convex hull
    of 3-6 points drawn over the image widened by half its size on each side, each with its own gain."""
    height, width = shape_hw
    gain = np.ones((height, width), dtype=np.float32)
    for _ in range(int(rng.integers(1, SHADOW_MAX_POLYGONS + 1))):
        points = rng.uniform(-0.5, 1.5, (int(rng.integers(3, 7)), 2)) * np.array([width, height])
        hull = cv2.convexHull(np.round(points).astype(np.int32))
        mask = np.zeros((height, width), dtype=np.uint8)
        cv2.fillConvexPoly(mask, hull, 1)
        gain[mask.astype(bool)] *= np.float32(np.exp(rng.uniform(*SHADOW_LOG_GAIN)))
    return gain[..., None]


def erased_rectangle(shape_hw: tuple[int, int], rng: np.random.Generator) -> tuple[slice, slice]:
    """Rows and columns of one random-erasing rectangle of an (H,W) sample: area s·H·W with s ~
    U(ERASE_AREA_FRACTION), aspect r ~ log-uniform over ERASE_ASPECT, so h = √(s·H·W·r) and w = √(s·H·W/r),
    each clipped to the sample; its corner is uniform over the positions where it fits."""
    height, width = shape_hw
    area = rng.uniform(*ERASE_AREA_FRACTION) * height * width
    aspect = np.exp(rng.uniform(*np.log(ERASE_ASPECT)))
    h = int(np.clip(round(np.sqrt(area * aspect)), 1, height))
    w = int(np.clip(round(np.sqrt(area / aspect)), 1, width))
    top, left = int(rng.integers(0, height - h + 1)), int(rng.integers(0, width - w + 1))
    return slice(top, top + h), slice(left, left + w)


@dataclass(frozen=True)
class Augmentation:
    """Colour jitter strength in [0, 1]; shadow, RGB dropout and random erasing probabilities in [0, 1]."""

    color_jitter: float = 0.0
    rgb_dropout: float = 0.0
    shadows: float = 0.0
    random_erasing: float = 0.0

    def __post_init__(self) -> None:
        for name in ("color_jitter", "rgb_dropout", "shadows", "random_erasing"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise TrainingError(f"{name}: expected a value in [0, 1], got {value}")

    @property
    def active(self) -> bool:
        return self.color_jitter > 0 or self.rgb_dropout > 0 or self.shadows > 0 or self.random_erasing > 0

    def apply(self, image_hwc: NDArray[np.float32], rng: np.random.Generator,
              mean_rgb: NDArray[np.float32]) -> NDArray[np.float32]:
        """Augmented copy of ``image_hwc``; ``mean_rgb`` (3,) is the training split's mean colour."""
        out = np.array(image_hwc, dtype=np.float32, copy=True)
        rgb = out[..., :3]
        if self.color_jitter > 0:
            M, contrast = colour_matrix(self.color_jitter, rng)
            mapped = rgb.reshape(-1, 3) @ M.T.astype(np.float32)
            grey = np.float32(mapped.mean())
            rgb[...] = np.clip(contrast * (mapped - grey) + grey, 0.0, 1.0).reshape(rgb.shape)
        if self.shadows > 0 and rng.random() < self.shadows:
            np.clip(rgb * shadow_gain(rgb.shape[:2], rng), 0.0, 1.0, out=rgb)
        if self.rgb_dropout > 0 and out.shape[2] == 4 and rng.random() < self.rgb_dropout:
            blank_colour(out, mean_rgb)
        if self.random_erasing > 0 and rng.random() < self.random_erasing:
            rows, cols = erased_rectangle(out.shape[:2], rng)
            patch = out[rows, cols]  # a view: the sample changes with it
            blank_colour(patch, mean_rgb)
            patch[..., 3:] = 0.0  # no return, in every range encoding
        return out
