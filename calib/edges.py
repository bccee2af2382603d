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

from fusionloc.calib.kernels import decay_along_rows
from fusionloc.errors import InputError

DEFAULT_ALPHA = 1.0 / 3.0
DEFAULT_GAMMA = 0.98


def grey_float(image: NDArray[np.generic]) -> NDArray[np.float32]:
    """Grey image (H,W) float32 in [0, 1] from a uint8/uint16/float image (H,W) or (H,W,3) BGR/RGB."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2GRAY)
    elif img.ndim != 2:
        raise InputError(f"image: expected shape (H,W) or (H,W,3), got {img.shape}")
    grey = img.astype(np.float32)
    if img.dtype in (np.uint8, np.uint16):
        # in place (one image buffer alive, not two: large temporaries cost page faults)
        np.divide(grey, np.float32(np.iinfo(img.dtype).max), out=grey)
    return grey


def sobel_magnitude(grey: NDArray[np.float32]) -> NDArray[np.float32]:
    """3x3 Sobel gradient magnitude sqrt(gx^2 + gy^2) (H,W) float32 of a float32 image."""
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    # elementwise IEEE float32 arithmetic, in place: the same bits on every run (cv2.magnitude's are not)
    np.multiply(gx, gx, out=gx)
    np.multiply(gy, gy, out=gy)
    np.add(gx, gy, out=gx)
    return np.sqrt(gx, out=gx)


def sobel_edges(image: NDArray[np.generic]) -> NDArray[np.float32]:
    """Edge image E (H,W) float32: Sobel gradient magnitude of the grey image, scaled to max 1."""
    magnitude = sobel_magnitude(grey_float(image))
    peak = float(magnitude.max(initial=0.0))
    if peak > 0:
        np.divide(magnitude, np.float32(peak), out=magnitude)
    return magnitude


def chessboard_max_decay(edges: NDArray[np.floating], gamma: float = DEFAULT_GAMMA) -> NDArray[np.float32]:
    """``M(i,j) = max_{x,y} E(x,y) * gamma^max(|x-i|,|y-j|)`` exactly, for E >= 0 (H,W) float32.

    A shortest 8-connected path of chessboard length d is d1 steps along one axis, then d - d1
    steps along one diagonal. So 1-D decay passes (:func:`decay_along_rows`, each a sweep there and
    back), along the rows, the columns, then both diagonals, each on the previous one's result,
    give the exact maximum in O(H W): every value is an E times gamma^L for a real path of
    length L >= d, and the shortest path is among them. A value at distance d is formed by d
    float32 products with gamma, as d iterated 3x3 dilations form it.
    """
    if not 0.0 < gamma < 1.0:
        raise InputError(f"gamma: expected 0 < gamma < 1, got {gamma}")
    E = np.ascontiguousarray(edges, dtype=np.float32)
    if E.ndim != 2:
        raise InputError(f"edges: expected shape (H,W), got {E.shape}")
    if E.size == 0:
        return E.copy()
    if E.min() < 0:
        raise InputError("edges: expected non-negative edge strengths")
    g = np.float32(gamma)
    along_columns = np.asarray(cv2.transpose(E), dtype=np.float32)  # a copy whose rows are E's columns
    decay_along_rows(along_columns, g, 0)  # steps along the image rows (x)
    M = np.asarray(cv2.transpose(along_columns), dtype=np.float32)
    decay_along_rows(M, g, 0)  # steps along y
    decay_along_rows(M, g, 1)  # diagonal steps (1, 1)
    decay_along_rows(M, g, -1)  # diagonal steps (1, -1)
    return M


def inverse_distance_transform(edges: NDArray[np.floating], alpha: float = DEFAULT_ALPHA,
                               gamma: float = DEFAULT_GAMMA) -> NDArray[np.float32]:
    """Velas eq. 3: ``D = alpha * E + (1 - alpha) * max E * gamma^chessboard distance`` (H,W) float32."""
    if not 0.0 <= alpha <= 1.0:
        raise InputError(f"alpha: expected 0 <= alpha <= 1, got {alpha}")
    E = np.asarray(edges, dtype=np.float32)
    D = chessboard_max_decay(E, gamma)
    np.multiply(D, np.float32(1.0 - alpha), out=D)
    # alpha * E + (1 - alpha) * M, the sum in the same order as before, without a third image buffer
    return np.add(np.float32(alpha) * E, D, out=D)


def edge_distance_image(image: NDArray[np.generic], alpha: float = DEFAULT_ALPHA,
                        gamma: float = DEFAULT_GAMMA) -> NDArray[np.float32]:
    """D (H,W) float32 of an image: Sobel edges, then the inverse distance transform."""
    return inverse_distance_transform(sobel_edges(image), alpha, gamma)
