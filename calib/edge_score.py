"""Edge-alignment score of an extrinsic (Velas et al. 2014, eq. 4)::

    S(T) = sum_frames sum_points D_f(project(T * p)) * X_p

``D_f`` is the inverse distance transform of frame f's image edges and ``X_p`` the LiDAR edge
weight. Only points with X_p above a threshold enter, stored once as float32. The distortion
model is applied once per frame by resampling ``D`` to the undistorted camera
(``D_u(p) = D(distort(p))``), so each score only needs a pinhole projection; ``D_u`` is sampled
bilinearly (OpenCV remap), so the score is continuous in T.

With ``centre=True`` (the default) each frame's mean of D is subtracted first: without it every
point that enters the image adds a positive amount, so the raw score grows with the number of
points in view and rolls/forward shifts that pull more points into the image win. Pure
numpy/OpenCV; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.transforms import check_finite, check_shape
from fusionloc.errors import InputError

# cv2.remap needs maps narrower than SHRT_MAX: lay the samples out in rows of this width.
_REMAP_ROW = 1024
DEFAULT_MIN_DEPTH_M = 0.1


@dataclass(frozen=True)
class EdgeFrame:
    """One frame of the score: LiDAR edge points (M,3) float32 with weights (M,) float32 and
    the image's inverse distance transform resampled to the undistorted camera (H,W) float32."""

    points_lidar: NDArray[np.float32]
    weights: NDArray[np.float32]
    distance_image: NDArray[np.float32]


def make_edge_frame(points_lidar: ArrayLike, weights: ArrayLike, distance_image: ArrayLike,
                    camera: CameraModel, *, min_weight: float = 0.0, centre: bool = True,
                    centre_window_px: int = 0) -> EdgeFrame:
    """Keep the points with weight > ``min_weight``; check the image matches the intrinsics;
    with ``centre`` subtract the mean of D (see the module notes), over the whole image or, with
    ``centre_window_px`` > 1, over that window around each pixel (textured areas then score no
    more than plain ones: only edges stronger than their surroundings count)."""
    P = check_finite(check_shape(points_lidar, (None, 3), "points_lidar"), "points_lidar")
    X = check_finite(check_shape(weights, (len(P),), "edge weights"), "edge weights")
    D = np.asarray(distance_image, dtype=np.float32)
    if D.shape != (camera.height, camera.width):
        raise InputError(f"distance image: expected {camera.width}x{camera.height} for the intrinsics, "
                         f"got {D.shape[1] if D.ndim > 1 else '?'}x{D.shape[0]}")
    keep = X > min_weight
    if centre and centre_window_px > 1:
        D = D - cv2.blur(D, (centre_window_px, centre_window_px), borderType=cv2.BORDER_REFLECT)
    elif centre:
        D = D - np.float32(D.mean())
    D_undistorted = camera.undistort_image(D)
    return EdgeFrame(P[keep].astype(np.float32), X[keep].astype(np.float32), np.ascontiguousarray(D_undistorted))


def _remap(D: NDArray[np.float32], map_u: NDArray[np.float32], map_v: NDArray[np.float32]) -> NDArray[np.float32]:
    """``D`` (H,W) at the pixels of the maps (rows of at most _REMAP_ROW), bilinear, 0 outside the image."""
    out = cv2.remap(D, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return np.asarray(out, dtype=np.float32)


def sample_bilinear(D: NDArray[np.float32], u: NDArray[np.float32], v: NDArray[np.float32]) -> NDArray[np.float32]:
    """``D`` (H,W) at pixels (u, v) (M,), bilinear, 0 outside the image (OpenCV remap)."""
    n = len(u)
    rows = -(-n // _REMAP_ROW)
    pad = rows * _REMAP_ROW - n
    mu = np.pad(u, (0, pad), constant_values=-10.0).reshape(rows, _REMAP_ROW)
    mv = np.pad(v, (0, pad), constant_values=-10.0).reshape(rows, _REMAP_ROW)
    return _remap(D, mu, mv).reshape(-1)[:n]


class EdgeScorer:
    """Scores extrinsics ``T_cam_lidar`` (4,4) on a fixed set of frames seen by one camera."""

    def __init__(self, frames: list[EdgeFrame], camera: CameraModel, *, min_depth_m: float = DEFAULT_MIN_DEPTH_M):
        if not frames:
            raise InputError("edge score: no frames")
        self.camera = camera
        self.frames = frames
        self.min_depth_m = np.float32(min_depth_m)
        self.points = np.concatenate([f.points_lidar for f in frames]).astype(np.float32)
        self.weights = np.concatenate([f.weights for f in frames]).astype(np.float32)
        counts = [len(f.points_lidar) for f in frames]
        self.bounds = np.concatenate([[0], np.cumsum(counts)])
        self.n_points = int(len(self.points))
        # remap's layout: frame i's points fill rows row_bounds[i].. of a (rows, _REMAP_ROW) map from their
        # start; the rest of its last row keeps pointing outside the image (each score rewrites the points)
        self.row_bounds = np.concatenate([[0], np.cumsum([-(-n // _REMAP_ROW) for n in counts])])
        self._maps = np.full((2, int(self.row_bounds[-1]) * _REMAP_ROW), -10.0, np.float32)

    def _pixels(self, T_cam_lidar: NDArray[np.float64]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Undistorted pixel coordinates (u, v) of all points; points behind the camera get u = -10."""
        P = cv2.transform(self.points.reshape(-1, 1, 3), np.asarray(T_cam_lidar[:3], dtype=np.float32))[:, 0]
        z = P[:, 2]
        front = z > self.min_depth_m
        inv_z = np.float32(1.0) / np.where(front, z, np.float32(1.0))
        K = self.camera.K
        x = P[:, 0] * inv_z
        y = P[:, 1] * inv_z
        u = np.float32(K[0, 0]) * x + np.float32(K[0, 1]) * y + np.float32(K[0, 2])
        v = np.float32(K[1, 1]) * y + np.float32(K[1, 2])
        u[~front] = -10.0  # outside the image: remap's border gives 0
        return u, v

    def points_in_view(self, T_cam_lidar: ArrayLike) -> int:
        """Number of edge points that project into the (undistorted) image."""
        u, v = self.pixels(T_cam_lidar)
        return int(((u >= 0) & (u <= self.camera.width - 1) & (v >= 0) & (v <= self.camera.height - 1)).sum())

    def pixels(self, T_cam_lidar: ArrayLike) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Undistorted pixel coordinates (u, v) (M,) of every edge point (u = -10 behind the camera)."""
        T = check_finite(check_shape(T_cam_lidar, (4, 4), "T_cam_lidar"), "T_cam_lidar")
        return self._pixels(T)

    def samples(self, T_cam_lidar: ArrayLike) -> NDArray[np.float32]:
        """D_f at every projected edge point (M,), frames in order (0 outside the image)."""
        u, v = self.pixels(T_cam_lidar)
        mu, mv = self._maps.reshape(2, -1, _REMAP_ROW)
        out = np.zeros(self.n_points, np.float32)
        for i, frame in enumerate(self.frames):
            a, b = self.bounds[i], self.bounds[i + 1]
            if b > a:
                start, rows = self.row_bounds[i] * _REMAP_ROW, slice(self.row_bounds[i], self.row_bounds[i + 1])
                self._maps[0, start:start + b - a], self._maps[1, start:start + b - a] = u[a:b], v[a:b]
                out[a:b] = _remap(frame.distance_image, mu[rows], mv[rows]).reshape(-1)[:b - a]
        return out

    def frame_scores(self, T_cam_lidar: ArrayLike) -> NDArray[np.float64]:
        """Velas eq. 4 per frame: (F,) the weighted sum of D at the projected edge points."""
        sampled = self.samples(T_cam_lidar)
        scores = np.zeros(len(self.frames))
        for i in range(len(self.frames)):
            a, b = self.bounds[i], self.bounds[i + 1]
            # einsum's own single-threaded loop: a fixed summation order, unlike a threaded BLAS dot
            scores[i] = float(np.einsum("i,i->", sampled[a:b], self.weights[a:b]))
        return scores

    def score(self, T_cam_lidar: ArrayLike) -> float:
        """Velas eq. 4: the total score over all frames."""
        return float(self.frame_scores(T_cam_lidar).sum())
