"""Can the frames of an edge score constrain all six axes of the extrinsic? Checked before refining.

At the start extrinsic, over the LiDAR edge points that project into the images:

- frames: a frame with fewer than ``min_edge_points`` edge points in view adds nothing; fewer
  usable frames than ``min_frames`` is a refusal (:class:`ObservabilityError`);
- depth spread: a translation t moves a point at depth z by ``f t / z`` pixels and a rotation
  by about ``f theta`` whatever its depth, so with one depth for all points (spread of 1/z small
  against its mean) the lateral translations are confounded with the rotations;
- edge directions: an edge constrains only the motion across it. The weighted structure tensor
  of the image's distance transform at the points, ``J = sum X_p grad D grad D^T``, has a small
  eigenvalue when all edges are parallel; motion along them is then unconstrained;
- bearing spread: the normalised image coordinates (x/z, y/z) of the points must span the image
  in both directions, or rotation about the optical axis and the depth shift are not seen.

Each failed test but the first is a warning naming the axes. Pure numpy/OpenCV; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.edge_score import EdgeScorer, sample_bilinear
from fusionloc.errors import CalibrationError, InputError


class ObservabilityError(CalibrationError):
    """The frames cannot constrain the extrinsic: refusing to refine."""


@dataclass(frozen=True)
class ObservabilityConfig:
    """Thresholds of the checks (see the module notes)."""

    min_frames: int = 2
    min_edge_points: int = 100
    min_inverse_depth_spread: float = 0.15
    min_edge_direction_ratio: float = 0.05
    min_bearing_spread: float = 0.05

    def __post_init__(self) -> None:
        if self.min_frames < 1 or self.min_edge_points < 1:
            raise InputError("observability config: expected min_frames >= 1 and min_edge_points >= 1")


@dataclass(frozen=True)
class Observability:
    """What the check found: usable frames, edge points in view, the measures, and warnings
    (each naming the axes it leaves unconstrained)."""

    usable_frames: int
    points_in_view: int
    inverse_depth_spread: float
    edge_direction_ratio: float
    bearing_spread: float
    warnings: tuple[str, ...]
    unconstrained_axes: tuple[str, ...]


def check_observability(scorer: EdgeScorer, T_cam_lidar: NDArray[np.float64],
                        config: ObservabilityConfig | None = None) -> Observability:
    """Run the checks at ``T_cam_lidar`` (4,4); raises :class:`ObservabilityError` when too few
    frames have edge points in view."""
    cfg = config or ObservabilityConfig()
    cam = scorer.camera
    u, v = scorer.pixels(T_cam_lidar)
    inside = (u >= 0) & (u <= cam.width - 1) & (v >= 0) & (v <= cam.height - 1)
    frame_of = np.repeat(np.arange(len(scorer.frames)), np.diff(scorer.bounds))
    per_frame = np.bincount(frame_of[inside], minlength=len(scorer.frames))
    usable = int((per_frame >= cfg.min_edge_points).sum())
    if usable < cfg.min_frames:
        raise ObservabilityError(
            f"fine stage: {usable} of {len(scorer.frames)} frames have >= {cfg.min_edge_points} LiDAR edge points "
            f"in view (most: {int(per_frame.max(initial=0))}); the extrinsic needs >= {cfg.min_frames} such frames: "
            "refusing to refine (give more scan/image pairs from different places)")
    P = scorer.points.astype(np.float64) @ T_cam_lidar[:3, :3].T + T_cam_lidar[:3, 3]
    P = P[inside]
    inv_z = 1.0 / P[:, 2]
    depth_spread = float(np.std(inv_z) / np.mean(inv_z))
    bearings = P[:, :2] * inv_z[:, None]
    bearing_spread = float(np.sqrt(max(np.linalg.eigvalsh(np.cov(bearings.T))[0], 0.0)))
    J = np.zeros((2, 2))
    for i, frame in enumerate(scorer.frames):  # J = sum X grad D grad D^T over each frame's points
        pick = np.flatnonzero(inside & (frame_of == i))
        if len(pick) == 0:
            continue
        gx = np.asarray(cv2.Sobel(frame.distance_image, cv2.CV_32F, 1, 0, ksize=3), dtype=np.float32)
        gy = np.asarray(cv2.Sobel(frame.distance_image, cv2.CV_32F, 0, 1, ksize=3), dtype=np.float32)
        g = np.stack([sample_bilinear(gx, u[pick], v[pick]), sample_bilinear(gy, u[pick], v[pick])], axis=1)
        J += (g * scorer.weights[pick, None]).T.astype(np.float64) @ g.astype(np.float64)
    lam, vec = np.linalg.eigh(J)
    direction_ratio = float(lam[0] / lam[1]) if lam[1] > 0 else 0.0
    warnings: list[str] = []
    axes: list[str] = []
    if depth_spread < cfg.min_inverse_depth_spread:
        warnings.append(f"edge points at nearly one depth (spread of 1/z {depth_spread:.2f} < "
                        f"{cfg.min_inverse_depth_spread}): trans_x_cm, trans_y_cm confounded with the rotations")
        axes += ["trans_x_cm", "trans_y_cm"]
    if direction_ratio < cfg.min_edge_direction_ratio:
        along = vec[:, 0]  # the weak gradient direction: motion along it is not seen
        named = ["rot_y_deg", "trans_x_cm"] if abs(along[0]) > abs(along[1]) else ["rot_x_deg", "trans_y_cm"]
        warnings.append(f"image edges nearly parallel (structure tensor ratio {direction_ratio:.3f} < "
                        f"{cfg.min_edge_direction_ratio}): {', '.join(named)} unconstrained")
        axes += named
    if bearing_spread < cfg.min_bearing_spread:
        warnings.append(f"edge points on a narrow strip of the image (bearing spread {bearing_spread:.3f} < "
                        f"{cfg.min_bearing_spread}): rot_z_deg, trans_z_cm unconstrained")
        axes += ["rot_z_deg", "trans_z_cm"]
    return Observability(usable, int(inside.sum()), depth_spread, direction_ratio, bearing_spread, tuple(warnings),
                         tuple(dict.fromkeys(axes)))
