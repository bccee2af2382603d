"""Point cloud -> image projection with a z-buffer (the nearest return wins).

Pure numpy; no I/O. A point lands in the pixel whose centre is nearest to its projection:
column ``floor(u + 0.5)``, row ``floor(v + 0.5)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.kernels import zbuffer_points_kernel
from fusionloc.calib.transforms import check_shape
from fusionloc.errors import InputError

RangeMode = Literal["euclidean", "z"]
DEFAULT_MIN_DEPTH_M = 0.05


@dataclass(frozen=True)
class ImageProjection:
    """Per-point result of projecting N camera-frame points.

    ``uv`` (N,2) float pixel coordinates (NaN behind the camera); ``in_image`` (N,) bool, true where
    the point is in front (z > min depth) and lands inside the image; ``pixel_index`` (N,) int64
    row-major index ``row * width + col`` (-1 where not in the image); ``range_m`` (N,) the value a
    range image stores (Euclidean distance or z, by mode).
    """

    uv: NDArray[np.float64]
    in_image: NDArray[np.bool_]
    pixel_index: NDArray[np.int64]
    range_m: NDArray[np.float64]


def project_points(points_cam: ArrayLike, camera: CameraModel, *, mode: RangeMode = "euclidean",
                   min_depth_m: float = DEFAULT_MIN_DEPTH_M) -> ImageProjection:
    """Project camera-frame points (N,3) with ``camera`` (distortion included)."""
    P = check_shape(points_cam, (None, 3), "points_cam")
    z = P[:, 2]
    front = z > min_depth_m
    uv = camera.project(P)
    with np.errstate(invalid="ignore"):
        u_shift = uv[:, 0] + 0.5
        v_shift = uv[:, 1] + 0.5
        # non-negative, so truncation equals floor
        inside = front & (u_shift >= 0) & (u_shift < camera.width) & (v_shift >= 0) & (v_shift < camera.height)
    pixel = np.full(len(P), -1, dtype=np.int64)
    pixel[inside] = v_shift[inside].astype(np.int64) * camera.width + u_shift[inside].astype(np.int64)
    if mode == "euclidean":
        rng = np.sqrt(np.einsum("ij,ij->i", P, P))
    elif mode == "z":
        rng = z.copy()
    else:
        raise ValueError(f"mode: expected 'euclidean' or 'z', got {mode!r}")
    return ImageProjection(uv, inside, pixel, rng)


def zbuffer(pixel_index: NDArray[np.int64], depth: NDArray[np.floating], shape: tuple[int, int],
            values: NDArray[np.floating] | None = None) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Keep the nearest point per pixel.

    ``pixel_index`` (N,) row-major indices (negative = skip), ``depth`` (N,) >= 0 the ordering key,
    ``values`` (N,) what to store (default: depth). Returns the image (H,W) float32, 0 where empty,
    and ``visible`` (N,) bool, true for the points kept.
    """
    h, w = shape
    keep = np.flatnonzero(pixel_index >= 0)
    idx = pixel_index[keep]
    d = np.asarray(depth, dtype=np.float64)[keep]
    image = np.zeros(h * w, dtype=np.float32)
    visible = np.zeros(len(pixel_index), dtype=bool)
    if len(keep):
        # Sort by pixel, then by depth inside a pixel, with one float64 key in [idx, idx + 1).
        span = float(d.max()) + 1.0
        order = np.argsort(idx + np.clip(d, 0.0, None) / span)
        idx_sorted = idx[order]
        first = np.ones(len(order), dtype=bool)
        first[1:] = idx_sorted[1:] != idx_sorted[:-1]
        chosen = keep[order[first]]
        visible[chosen] = True
        src = depth if values is None else values
        image[idx_sorted[first]] = np.asarray(src, dtype=np.float32)[chosen]
    return image.reshape(h, w), visible


def range_image(points_cam: ArrayLike, camera: CameraModel, *, mode: RangeMode = "euclidean",
                min_depth_m: float = DEFAULT_MIN_DEPTH_M) -> NDArray[np.float32]:
    """Range image (H,W) float32 in metres, 0 = no return; nearest return per pixel."""
    P = check_shape(points_cam, (None, 3), "points_cam")
    P = P[P[:, 2] > min_depth_m]  # cull points behind the camera before projecting
    proj = project_points(P, camera, mode=mode, min_depth_m=min_depth_m)
    image, _ = zbuffer(proj.pixel_index, proj.range_m, (camera.height, camera.width))
    return image


def zbuffer_lidar_points(points_lidar: ArrayLike, T_cam_lidar: ArrayLike, camera: CameraModel,
                         out: NDArray[np.float32] | NDArray[np.uint16], *, mode: RangeMode = "euclidean",
                         min_depth_m: float = DEFAULT_MIN_DEPTH_M) -> None:
    """Z-buffer LiDAR-frame points (N,3) seen by ``camera`` into ``out`` (zeros on entry), in one compiled pass.

    ``out`` float32 (camera size or smaller) receives metres; uint16 receives millimetres (1..65535).
    A smaller ``out`` keeps the nearest return whose full-resolution pixel centre falls in each pixel.
    """
    P = np.asarray(points_lidar)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"points_lidar: expected shape (N,3), got {P.shape}")
    if P.dtype not in (np.float32, np.float64):
        P = P.astype(np.float64)
    if mode not in ("euclidean", "z"):
        raise InputError(f"range mode: expected 'euclidean' or 'z', got {mode!r}")
    T = check_shape(T_cam_lidar, (4, 4), "T_cam_lidar")
    zbuffer_points_kernel(np.ascontiguousarray(P), T, camera.K, camera.model_code, camera.distortion,
                          camera.has_distortion, camera.max_valid_r2, camera.width, camera.height, float(min_depth_m),
                          mode == "euclidean", out.dtype == np.uint16, out)


def lidar_range_image(points_lidar: ArrayLike, T_cam_lidar: ArrayLike, camera: CameraModel, *,
                      mode: RangeMode = "euclidean", min_depth_m: float = DEFAULT_MIN_DEPTH_M) -> NDArray[np.float32]:
    """Range image of LiDAR-frame points (N,3) seen by ``camera`` through ``T_cam_lidar``.

    Same result as ``range_image(transform_points(T_cam_lidar, points_lidar), camera)``, in one
    compiled pass (transform, cull, project, z-buffer).
    """
    image = np.zeros((camera.height, camera.width), dtype=np.float32)
    zbuffer_lidar_points(points_lidar, T_cam_lidar, camera, image, mode=mode, min_depth_m=min_depth_m)
    return image
