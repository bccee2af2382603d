"""Camera models: pinhole with plumb_bob distortion (k1 k2 p1 p2 k3) and equidistant fisheye (k1..k4).

Points are in the camera optical frame (x right, y down, z forward), metres; pixels are (u, v) with
the centre of the top-left pixel at (0, 0), as in OpenCV. Results equal ``cv2.projectPoints`` and
``cv2.fisheye.projectPoints``. Pure numpy (OpenCV only for image remapping); no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusionloc.calib.kernels import MODEL_FISHEYE, MODEL_PINHOLE, distort_array
from fusionloc.calib.transforms import check_finite, check_shape
from fusionloc.errors import InputError

Array = NDArray[np.float64]
ModelName = Literal["pinhole", "fisheye"]
DISTORTION_LENGTH = {"pinhole": 5, "fisheye": 4}
NEWTON_ITERATIONS = 20


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of one camera.

    ``model`` "pinhole" uses plumb_bob ``distortion`` = (k1, k2, p1, p2, k3); "fisheye" uses the
    equidistant model with (k1, k2, k3, k4). ``K`` is the 3x3 camera matrix (fx, skew, cx; 0, fy, cy).
    """

    model: ModelName
    width: int
    height: int
    K: Array
    distortion: Array = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self) -> None:
        if self.model not in DISTORTION_LENGTH:
            raise InputError(f"camera model: expected 'pinhole' or 'fisheye', got {self.model!r}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise InputError(f"camera size: expected positive width and height, got {self.width}x{self.height}")
        K = check_finite(check_shape(self.K, (3, 3), "camera K"), "camera K")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise InputError(f"camera K: expected [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {K.tolist()}")
        dist = np.asarray(self.distortion, dtype=np.float64).ravel()
        want = DISTORTION_LENGTH[self.model]
        if self.model == "pinhole" and dist.size == 4:
            dist = np.append(dist, 0.0)  # plumb_bob without k3
        if dist.size != want:
            raise InputError(f"camera distortion: {self.model} expects {want} coefficients, got {dist.size}")
        check_finite(dist, "camera distortion")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "distortion", dist)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.distortion != 0))

    @cached_property
    def max_valid_r2(self) -> float:
        """Squared normalised radius (x/z)^2 + (y/z)^2 up to which the radial distortion is one-to-one.

        Strong distortion terms fold the mapping back: beyond the first zero of its slope,
        d/dr [r (1 + k1 r^2 + k2 r^4 + k3 r^6)] = 1 + 3 k1 r^2 + 5 k2 r^4 + 7 k3 r^6 (plumb_bob; for the
        equidistant model the same in theta with k1..k4 and r = tan theta), a point far outside the
        field of view would land inside the image. :meth:`project` marks such points invalid. inf when
        the mapping never folds.
        """
        d = self.distortion
        if self.model == "fisheye":
            roots = np.roots([9 * d[3], 7 * d[2], 5 * d[1], 3 * d[0], 1.0])  # in theta^2
        else:
            roots = np.roots([7 * d[4], 5 * d[1], 3 * d[0], 1.0])  # in r^2
        positive = [float(r.real) for r in roots if abs(r.imag) < 1e-12 and r.real > 0]
        if not positive:
            return np.inf
        if self.model == "fisheye":
            theta = np.sqrt(min(positive))
            return float(np.tan(theta) ** 2) if theta < np.pi / 2 else np.inf
        return min(positive)

    # --- normalised image plane <-> pixels ---------------------------------------------------
    def _to_pixels(self, xy: Array) -> Array:
        K = self.K
        u = K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2]
        v = K[1, 1] * xy[:, 1] + K[1, 2]
        return np.stack([u, v], axis=1)

    def _from_pixels(self, uv: Array) -> Array:
        K = self.K
        y = (uv[:, 1] - K[1, 2]) / K[1, 1]
        x = (uv[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        return np.stack([x, y], axis=1)

    def distort(self, xy: Array) -> Array:
        """Map undistorted normalised coordinates (x/z, y/z) (N,2) to distorted ones (N,2)."""
        return distort_array(np.ascontiguousarray(xy, dtype=np.float64), self.model_code, self.distortion)

    @property
    def model_code(self) -> int:
        return MODEL_FISHEYE if self.model == "fisheye" else MODEL_PINHOLE

    def undistort_normalized(self, xy_d: Array) -> Array:
        """Inverse of :meth:`distort` by Newton iterations (N,2) -> (N,2)."""
        if not self.has_distortion:
            return xy_d.copy()
        if self.model == "fisheye":
            return self._undistort_fisheye(xy_d)
        k1, k2, p1, p2, k3 = self.distortion
        xy = xy_d.copy()
        for _ in range(NEWTON_ITERATIONS):
            x, y = xy[:, 0], xy[:, 1]
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
            res = self.distort(xy) - xy_d
            # Jacobian of the plumb_bob map
            j11 = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
            j12 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
            j22 = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
            det = j11 * j22 - j12 * j12
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            xy = xy - np.stack([(j22 * res[:, 0] - j12 * res[:, 1]) / det,
                                (j11 * res[:, 1] - j12 * res[:, 0]) / det], axis=1)
            if np.abs(res).max(initial=0.0) < 1e-14:
                break
        return xy

    def _undistort_fisheye(self, xy_d: Array) -> Array:
        k1, k2, k3, k4 = self.distortion
        theta_d = np.hypot(xy_d[:, 0], xy_d[:, 1])
        theta = theta_d.copy()
        for _ in range(NEWTON_ITERATIONS):
            t2 = theta * theta
            f = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d
            df = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + 9.0 * k4 * t2)))
            theta = theta - f / df
        r = np.tan(np.clip(theta, 0.0, np.pi / 2 - 1e-9))
        scale = np.where(theta_d > 1e-12, r / np.maximum(theta_d, 1e-12), 1.0)
        return xy_d * scale[:, None]

    # --- public API ------------------------------------------------------------------------
    def project(self, points_cam: ArrayLike) -> Array:
        """Pixel coordinates (N,2) of camera-frame points (N,3); rows with z <= 0, or beyond the radius
        where the distortion folds (:attr:`max_valid_r2`), are NaN."""
        P = check_shape(points_cam, (None, 3), "points_cam")
        z = P[:, 2]
        front = z > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = P[:, :2] / z[:, None]
        if self.has_distortion:
            front &= np.einsum("ij,ij->i", xy, xy) < self.max_valid_r2
        uv = self._to_pixels(self.distort(xy) if self.has_distortion else xy)
        uv[~front] = np.nan
        return uv

    def unproject(self, pixels_uv: ArrayLike) -> Array:
        """Unit rays (N,3) in the camera frame through pixels (N,2)."""
        uv = check_shape(pixels_uv, (None, 2), "pixels_uv")
        xy = self.undistort_normalized(self._from_pixels(uv))
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def undistorted(self) -> CameraModel:
        """The same camera matrix and size with no distortion (the target of :meth:`undistort_image`)."""
        return CameraModel("pinhole", self.width, self.height, self.K.copy(), np.zeros(5))

    def undistort_image(self, image: NDArray[np.generic], interpolation: int = cv2.INTER_LINEAR) -> NDArray[np.generic]:
        """Resample ``image`` (H,W[,C]) to :meth:`undistorted` (same K, no distortion); pixels with no
        source in ``image`` are 0."""
        h, w = image.shape[:2]
        if (w, h) != self.size:
            raise InputError(f"image: expected {self.width}x{self.height} for these intrinsics, got {w}x{h}")
        if not self.has_distortion:
            return image.copy()
        if self.model == "fisheye":
            map1, map2 = cv2.fisheye.initUndistortRectifyMap(
                self.K, self.distortion, np.eye(3), self.K, self.size, cv2.CV_32FC1)
        else:
            map1, map2 = cv2.initUndistortRectifyMap(self.K, self.distortion, None, self.K, self.size, cv2.CV_32FC1)
        if np.isfinite(self.max_valid_r2):
            # pixels whose ray lies beyond the fold of the distortion have no source: empty (0)
            u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
            xy = self._from_pixels(np.column_stack([u.ravel(), v.ravel()]))
            folded = (np.einsum("ij,ij->i", xy, xy) >= self.max_valid_r2).reshape(h, w)
            map1[folded] = -1.0
            map2[folded] = -1.0
        return cv2.remap(np.asarray(image), map1, map2, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def scaled(self, width: int, height: int) -> CameraModel:
        """This camera resampled to ``width`` x ``height`` (pixel-centre convention kept)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return CameraModel(self.model, width, height, K, self.distortion.copy())


def pinhole(width: int, height: int, fx: float, fy: float, cx: float, cy: float,
            distortion: ArrayLike = (0.0, 0.0, 0.0, 0.0, 0.0)) -> CameraModel:
    """Convenience constructor of a plumb_bob pinhole camera."""
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return CameraModel("pinhole", width, height, K, np.asarray(distortion, dtype=np.float64))
