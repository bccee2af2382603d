"""The range channel: a LiDAR scan rendered into the camera as uint16 millimetres (0 = no return).

Points are projected at the camera's full resolution with its distortion, then each full-resolution
pixel (col, row) maps to the stored pixel ``floor((col + 0.5) * W_out / W)`` (same for rows) and a
z-buffer keeps the nearest return per stored pixel. This equals a full-resolution z-buffer followed
by a min over each stored pixel's non-empty source pixels: empty pixels are never averaged in.
Pure numpy; no I/O. ``densify_mm`` is the optional documented fill.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.projection import RangeMode, project_points, zbuffer
from fusionloc.calib.transforms import check_shape, transform_points

MAX_RANGE_MM = 65535  # uint16; farther returns are left out (0)
DENSIFY_KERNEL_PX = 5


def range_channel_mm(points_lidar: ArrayLike, T_cam_lidar: ArrayLike, camera: CameraModel,
                     size_wh: tuple[int, int], mode: RangeMode = "euclidean") -> NDArray[np.uint16]:
    """Range image (H,W) uint16 in mm at ``size_wh`` = (W, H) of LiDAR points (N,3) seen by ``camera``."""
    pts = check_shape(points_lidar, (None, 3), "points_lidar")
    w_out, h_out = int(size_wh[0]), int(size_wh[1])
    proj = project_points(transform_points(T_cam_lidar, pts), camera, mode=mode)
    range_mm = np.rint(proj.range_m * 1000.0)
    keep = proj.in_image & (range_mm >= 1) & (range_mm <= MAX_RANGE_MM)
    full = proj.pixel_index[keep]
    row, col = np.divmod(full, camera.width)
    # pixel centre (col + 0.5) scaled to the stored width, floored (integer arithmetic)
    col_out = ((2 * col + 1) * w_out) // (2 * camera.width)
    row_out = ((2 * row + 1) * h_out) // (2 * camera.height)
    index = np.full(len(pts), -1, dtype=np.int64)
    index[keep] = row_out * w_out + col_out
    image, _ = zbuffer(index, range_mm, (h_out, w_out))
    return image.astype(np.uint16)


def densify_mm(range_mm: NDArray[np.uint16], kernel_px: int = DENSIFY_KERNEL_PX) -> NDArray[np.uint16]:
    """Fill empty pixels with the nearest return in a ``kernel_px`` square (morphological min filter).

    Pixels with a return keep their value; empty ones take the minimum non-zero range of their
    ``kernel_px`` x ``kernel_px`` neighbourhood (grey erosion with empty = +inf), else stay 0.
    """
    image = check_shape(range_mm, (None, None), "range_mm")
    filled = np.where(image > 0, image, np.inf).astype(np.float32)
    eroded = cv2.erode(filled, np.ones((kernel_px, kernel_px), np.uint8), borderType=cv2.BORDER_CONSTANT,
                       borderValue=np.inf)
    out = np.where(image > 0, image, np.where(np.isfinite(eroded), eroded, 0.0))
    return out.astype(np.uint16)
