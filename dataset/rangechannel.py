"""The range channel: a LiDAR scan rendered into the camera as uint16 millimetres (0 = no return).

The scan is projected at the camera's full resolution with its distortion and z-buffered
(:func:`fusionloc.calib.projection.lidar_range_image`); then each non-empty full-resolution pixel
(col, row) maps to the stored pixel ``floor((col + 0.5) * W_out / W)`` (same for rows) and the
nearest return per stored pixel is kept: empty pixels are never averaged in. Pure numpy; no I/O.
``densify_mm`` is the optional documented fill.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.projection import RangeMode, lidar_range_image, zbuffer
from fusionloc.calib.transforms import check_shape

MAX_RANGE_MM = 65535  # uint16; farther returns are left out (0)
DENSIFY_KERNEL_PX = 5


def downsample_nearest_mm(range_m: NDArray[np.floating], size_wh: tuple[int, int]) -> NDArray[np.uint16]:
    """Range image (H,W) metres (0 = empty) -> (H_out,W_out) uint16 mm keeping the nearest return."""
    image = check_shape(range_m, (None, None), "range_m")
    h, w = image.shape
    w_out, h_out = int(size_wh[0]), int(size_wh[1])
    row, col = np.nonzero(image)
    range_mm = np.rint(image[row, col] * 1000.0)
    keep = (range_mm >= 1) & (range_mm <= MAX_RANGE_MM)
    # pixel centre (col + 0.5) scaled to the stored width, floored (integer arithmetic)
    col_out = ((2 * col + 1) * w_out) // (2 * w)
    row_out = ((2 * row + 1) * h_out) // (2 * h)
    index = np.where(keep, row_out * w_out + col_out, -1)
    out, _ = zbuffer(index, range_mm, (h_out, w_out))
    return out.astype(np.uint16)


def range_channel_mm(points_lidar: ArrayLike, T_cam_lidar: ArrayLike, camera: CameraModel,
                     size_wh: tuple[int, int], mode: RangeMode = "euclidean") -> NDArray[np.uint16]:
    """Range image (H,W) uint16 in mm at ``size_wh`` = (W, H) of LiDAR points (N,3) seen by ``camera``."""
    full_m = lidar_range_image(points_lidar, T_cam_lidar, camera, mode=mode)
    return downsample_nearest_mm(full_m, size_wh)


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
