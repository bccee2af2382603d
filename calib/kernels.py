"""Compiled inner loops (numba) for the camera models and the z-buffered range image.

One implementation of the distortion maps serves both the vectorised :class:`CameraModel`
methods and the fused LiDAR -> range-image kernel, which transforms, culls, projects and
z-buffers each point in one pass (no temporaries per point).
"""

from __future__ import annotations

import numpy as np
from numba import njit

MODEL_PINHOLE = 0
MODEL_FISHEYE = 1


@njit(cache=True, inline="always")
def distort_point(x: float, y: float, model: int, d: np.ndarray) -> tuple[float, float]:
    """Normalised undistorted (x, y) -> distorted, plumb_bob (k1 k2 p1 p2 k3) or equidistant (k1..k4)."""
    if model == MODEL_PINHOLE:
        r2 = x * x + y * y
        radial = 1.0 + r2 * (d[0] + r2 * (d[1] + r2 * d[4]))
        xd = x * radial + 2.0 * d[2] * x * y + d[3] * (r2 + 2.0 * x * x)
        yd = y * radial + d[2] * (r2 + 2.0 * y * y) + 2.0 * d[3] * x * y
        return xd, yd
    # Equidistant: theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)
    r = np.sqrt(x * x + y * y)
    if r < 1e-12:
        return x, y
    theta = np.arctan(r)
    t2 = theta * theta
    theta_d = theta * (1.0 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3]))))
    s = theta_d / r
    return x * s, y * s


@njit(cache=True)
def distort_array(xy: np.ndarray, model: int, d: np.ndarray) -> np.ndarray:
    """:func:`distort_point` over (N,2)."""
    out = np.empty_like(xy)
    for i in range(xy.shape[0]):
        out[i, 0], out[i, 1] = distort_point(xy[i, 0], xy[i, 1], model, d)
    return out


@njit(cache=True)
def zbuffer_points_kernel(points: np.ndarray, T: np.ndarray, K: np.ndarray, model: int, d: np.ndarray,
                          distorted: bool, max_r2: float, width: int, height: int, min_depth: float, euclidean: bool,
                          to_mm: bool, out: np.ndarray) -> None:
    """Transform, cull, project and z-buffer each point into ``out`` (zeros on entry), nearest wins.

    ``points`` (N,3) in the source frame, ``T`` (4,4) source -> camera, ``K``/``d`` the camera of
    ``width`` x ``height`` (points beyond the normalised radius^2 ``max_r2`` where a distortion folds are
    left out); pixel = floor(uv + 0.5). ``out`` (H_out,W_out) may be smaller than the
    camera: a pixel lands where its centre falls. Values: the range (Euclidean or z) in metres, or
    with ``to_mm`` rounded millimetres in 1..65535 (farther returns are left out).
    """
    h_out, w_out = out.shape
    for i in range(points.shape[0]):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        z = T[2, 0] * px + T[2, 1] * py + T[2, 2] * pz + T[2, 3]
        if not z > min_depth:
            continue
        x = T[0, 0] * px + T[0, 1] * py + T[0, 2] * pz + T[0, 3]
        y = T[1, 0] * px + T[1, 1] * py + T[1, 2] * pz + T[1, 3]
        xn, yn = x / z, y / z
        if distorted:
            if not xn * xn + yn * yn < max_r2:
                continue
            xn, yn = distort_point(xn, yn, model, d)
        u = K[0, 0] * xn + K[0, 1] * yn + K[0, 2] + 0.5
        v = K[1, 1] * yn + K[1, 2] + 0.5
        if not (u >= 0.0 and v >= 0.0 and u < width and v < height):
            continue
        col, row = int(u), int(v)
        if w_out != width or h_out != height:  # pixel centre (col + 0.5) scaled to the output, floored
            col = ((2 * col + 1) * w_out) // (2 * width)
            row = ((2 * row + 1) * h_out) // (2 * height)
        value = np.sqrt(x * x + y * y + z * z) if euclidean else z
        if to_mm:
            value = np.rint(value * 1000.0)
            if value < 1.0 or value > 65535.0:
                continue
        current = out[row, col]
        if current == 0 or value < current:
            out[row, col] = value


@njit(cache=True)
def decay_along_rows(M: np.ndarray, g: np.float32, dj: int) -> None:
    """In place on (H,W) float32 ``M``: max-propagation with decay ``g`` per step along the
    direction (1, ``dj``) and back, ``M[i, j] = max(M[i, j], g * M[i -+ 1, j -+ dj])`` in a sweep
    down then a sweep up the rows (each row a vectorisable loop over the columns)."""
    h, w = M.shape
    j0, j1 = max(0, dj), w + min(0, dj)
    for i in range(1, h):
        prev, row = M[i - 1], M[i]
        for j in range(j0, j1):
            v = g * prev[j - dj]
            row[j] = v if v > row[j] else row[j]
    j0, j1 = max(0, -dj), w + min(0, -dj)
    for i in range(h - 2, -1, -1):
        prev, row = M[i + 1], M[i]
        for j in range(j0, j1):
            v = g * prev[j + dj]
            row[j] = v if v > row[j] else row[j]
