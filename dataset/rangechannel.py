"""The range channel: a LiDAR scan rendered into the camera as uint16 millimetres (0 = no return).

Each point is projected with the camera model at full resolution (distortion included, pixel
``(col, row) = floor(uv + 0.5)`` as in :mod:`fusionloc.calib.projection`); that full-resolution
pixel maps to the stored pixel ``floor((col + 0.5) * W_out / W)`` (same for rows) and a z-buffer
keeps the nearest return per stored pixel. This equals a full-resolution z-buffer followed by a
min over each stored pixel's non-empty source pixels: empty pixels are never averaged in. One
compiled pass per scan (transform, cull, project, map, z-buffer). ``densify_mm`` is the optional
documented fill. No I/O.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.projection import DEFAULT_MIN_DEPTH_M, RangeMode, zbuffer_lidar_points
from fusionloc.calib.transforms import check_shape
from fusionloc.errors import InputError

MAX_RANGE_MM = 65535  # uint16; farther returns are left out (0)
DENSIFY_KERNEL_PX = 5


def range_channel_mm(points_lidar: ArrayLike, T_cam_lidar: ArrayLike, camera: CameraModel,
                     size_wh: tuple[int, int], mode: RangeMode = "euclidean",
                     min_depth_m: float = DEFAULT_MIN_DEPTH_M) -> NDArray[np.uint16]:
    """Range image (H,W) uint16 in mm at ``size_wh`` = (W, H) of LiDAR points (N,3) seen by ``camera``."""
    w_out, h_out = int(size_wh[0]), int(size_wh[1])
    if w_out <= 0 or h_out <= 0:
        raise InputError(f"size_wh: expected positive width and height, got {size_wh}")
    out = np.zeros((h_out, w_out), dtype=np.uint16)
    zbuffer_lidar_points(points_lidar, T_cam_lidar, camera, out, mode=mode, min_depth_m=min_depth_m)
    return out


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
