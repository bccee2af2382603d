"""Image edges and the inverse distance transform of Velas et al. (2014).

E is the Sobel gradient magnitude of the grey image, scaled to [0, 1]. The inverse distance
transform spreads every edge to its surroundings with a geometric decay per pixel of chessboard
distance (Velas eq. 3)::

    D(i,j) = alpha * E(i,j) + (1 - alpha) * max_{x,y} E(x,y) * gamma^max(|x-i|, |y-j|)

Pure numpy/OpenCV on arrays; no I/O.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from fusionloc.errors import InputError

DEFAULT_ALPHA = 1.0 / 3.0
DEFAULT_GAMMA = 0.98
_KERNEL_3X3 = np.ones((3, 3), dtype=np.uint8)


def grey_float(image: NDArray[np.generic]) -> NDArray[np.float32]:
    """Grey image (H,W) float32 in [0, 1] from a uint8/uint16/float image (H,W) or (H,W,3) BGR/RGB."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2GRAY)
    elif img.ndim != 2:
        raise InputError(f"image: expected shape (H,W) or (H,W,3), got {img.shape}")
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    if img.dtype == np.uint16:
        return img.astype(np.float32) / 65535.0
    return img.astype(np.float32)


def sobel_magnitude(grey: NDArray[np.float32]) -> NDArray[np.float32]:
    """3x3 Sobel gradient magnitude sqrt(gx^2 + gy^2) (H,W) float32 of a float32 image."""
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    # elementwise IEEE float32 arithmetic: the same bits on every run (cv2.magnitude's are not)
    return np.sqrt(gx * gx + gy * gy)


def sobel_edges(image: NDArray[np.generic]) -> NDArray[np.float32]:
    """Edge image E (H,W) float32: Sobel gradient magnitude of the grey image, scaled to max 1."""
    magnitude = sobel_magnitude(grey_float(image))
    peak = float(magnitude.max(initial=0.0))
    return magnitude / np.float32(peak) if peak > 0 else magnitude


def chessboard_max_decay(edges: NDArray[np.floating], gamma: float = DEFAULT_GAMMA) -> NDArray[np.float32]:
    """``M(i,j) = max_{x,y} E(x,y) * gamma^max(|x-i|,|y-j|)`` exactly, for E >= 0 (H,W).

    A 3x3 dilation moves every value by one step of chessboard distance, so
    ``M_{k+1} = max(M_k, gamma * dilate3x3(M_k))`` holds the exact maximum over distance <= k+1;
    the loop stops when an iteration changes nothing.
    """
    if not 0.0 < gamma < 1.0:
        raise InputError(f"gamma: expected 0 < gamma < 1, got {gamma}")
    E = np.asarray(edges, dtype=np.float32)
    if E.ndim != 2:
        raise InputError(f"edges: expected shape (H,W), got {E.shape}")
    if E.size and E.min() < 0:
        raise InputError("edges: expected non-negative edge strengths")
    current = E.copy()
    spread = np.empty_like(current)
    g = np.float32(gamma)
    while True:
        cv2.dilate(current, _KERNEL_3X3, dst=spread, borderType=cv2.BORDER_CONSTANT, borderValue=0.0)
        spread *= g
        grown = spread > current
        if not grown.any():
            return current
        np.maximum(current, spread, out=current)


def inverse_distance_transform(edges: NDArray[np.floating], alpha: float = DEFAULT_ALPHA,
                               gamma: float = DEFAULT_GAMMA) -> NDArray[np.float32]:
    """Velas eq. 3: ``D = alpha * E + (1 - alpha) * max E * gamma^chessboard distance`` (H,W) float32."""
    if not 0.0 <= alpha <= 1.0:
        raise InputError(f"alpha: expected 0 <= alpha <= 1, got {alpha}")
    E = np.asarray(edges, dtype=np.float32)
    return (np.float32(alpha) * E + np.float32(1.0 - alpha) * chessboard_max_decay(E, gamma)).astype(np.float32)


def edge_distance_image(image: NDArray[np.generic], alpha: float = DEFAULT_ALPHA,
                        gamma: float = DEFAULT_GAMMA) -> NDArray[np.float32]:
    """D (H,W) float32 of an image: Sobel edges, then the inverse distance transform."""
    return inverse_distance_transform(sobel_edges(image), alpha, gamma)
