"""Coarse stage: the full 6-DOF extrinsic from the board's hole centres over all still poses.

Each pose gives the four hole centres in the LiDAR frame (from the cloud) and one or more image
hypotheses with the centres in pixels and in the camera frame (planar PnP of the known board).
Every hypothesis proposes an extrinsic by 3-D--3-D Kabsch on its four centres; the proposal whose
reprojection agrees with the most poses selects one hypothesis per pose (shadows and facades
that mimic the pattern disagree). Kabsch on all selected centres, then PnP refinement on the
pixel centres (OpenCV, Levenberg--Marquardt), then a joint fit of the LiDAR hole circles to the
image rim pixels of all poses give the coarse extrinsic. Pure numpy/scipy/OpenCV;
no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.detect_cloud import CloudDetection
from fusionloc.calib.detect_image import ImageDetection
from fusionloc.calib.transforms import check_shape, make_transform, transform_points
from fusionloc.errors import CalibrationError, GeometryError


@dataclass(frozen=True)
class CoarseConfig:
    """Minimum usable poses, hypothesis agreement threshold and degeneracy limits."""

    min_poses: int = 3
    inlier_px: float = 8.0
    inlier_radius_fraction: float = 0.15
    max_pose_rms_px: float = 3.0
    align_rims: bool = True
    rim_scale_m: float = 0.005
    min_normal_spread_deg: float = 5.0


@dataclass(frozen=True)
class PoseObservation:
    """Detections of one still pose: the cloud's and the image's hypotheses."""

    name: str
    cloud: CloudDetection
    images: list[ImageDetection]


@dataclass(frozen=True)
class CoarseResult:
    """Coarse ``T_cam_lidar`` (after PnP), the Kabsch estimate before it, the names of the poses
    used, the reasons for the rejected ones, and the residuals."""

    T_cam_lidar: NDArray[np.float64]
    T_kabsch: NDArray[np.float64]
    used: list[str]
    rejected: dict[str, str] = field(default_factory=dict)
    kabsch_rms_m: float = 0.0
    reprojection_rms_px: float = 0.0


def kabsch(points_src: NDArray[np.float64], points_dst: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rigid ``T_dst_src`` (4,4) minimising ``sum |dst - T src|^2`` for matched points (N,3), N >= 3."""
    src = check_shape(points_src, (None, 3), "points_src")
    dst = check_shape(points_dst, (len(src), 3), "points_dst")
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    a, b = dst - mu_dst, src - mu_src
    if np.linalg.svd(b, compute_uv=False)[1] < 1e-6 * max(1.0, float(np.abs(b).max())):
        raise GeometryError("Kabsch: the points are collinear, the rotation about their line is unobservable")
    rot, _ = Rotation.align_vectors(a, b)
    R = rot.as_matrix()
    return make_transform(R, mu_dst - R @ mu_src)


def _reprojection_rms(T_cam_lidar: NDArray[np.float64], cloud: CloudDetection, image: ImageDetection,
                      K: NDArray[np.float64]) -> float:
    P = transform_points(T_cam_lidar, cloud.centres_lidar)
    if np.any(P[:, 2] <= 0):
        return float("inf")
    uv = (P[:, :2] / P[:, 2:3]) @ K[:2, :2].T + K[:2, 2]
    return float(np.sqrt(np.mean(np.sum((uv - image.centres_px) ** 2, axis=1))))


def _check_geometry(observations: list[PoseObservation], cfg: CoarseConfig) -> None:
    """Refuse poses whose boards are all parallel."""
    normals = np.array([o.cloud.T_lidar_board[:3, 2] for o in observations])
    cos = np.clip(np.abs(normals @ normals.T), -1.0, 1.0)
    spread = float(np.degrees(np.arccos(cos.min())))
    if spread < cfg.min_normal_spread_deg:
        raise GeometryError(
            f"coarse stage: all {len(observations)} board poses are parallel (normals within {spread:.1f} deg "
            f"< {cfg.min_normal_spread_deg} deg): the rotation about the board normal is unobservable from the "
            "hole centres; tilt and turn the board between poses")


def estimate_coarse(observations: list[PoseObservation], camera: CameraModel,
                    config: CoarseConfig | None = None, rejected: dict[str, str] | None = None) -> CoarseResult:
    """Coarse ``T_cam_lidar`` from the detections of all poses (see the module notes).

    ``rejected`` carries the reasons of poses that failed detection, for the error message.
    Raises :class:`CalibrationError` when fewer than ``min_poses`` poses agree and
    :class:`GeometryError` for degenerate board poses.
    """
    cfg = config or CoarseConfig()
    reasons = dict(rejected or {})
    K = camera.K

    def failure(prefix: str) -> CalibrationError:
        detail = "; ".join(f"{k}: {v}" for k, v in reasons.items())
        return CalibrationError(f"{prefix}{' (' + detail + ')' if detail else ''}")

    if len(observations) < cfg.min_poses:
        raise failure(f"coarse stage: {len(observations)} usable board poses, need at least {cfg.min_poses}")
    best: tuple[int, float, list[int | None]] | None = None
    for obs in observations:
        for hyp in obs.images:
            T = kabsch(obs.cloud.centres_lidar, hyp.centres_cam)
            choice: list[int | None] = []
            total = 0.0
            for other in observations:
                errs = [_reprojection_rms(T, other.cloud, h, K) for h in other.images]
                q = int(np.argmin(errs))
                limit = max(cfg.inlier_px, cfg.inlier_radius_fraction * float(other.images[q].radii_px.mean()))
                choice.append(q if errs[q] < limit else None)
                total += min(errs[q], limit)
            count = sum(c is not None for c in choice)
            if best is None or count > best[0] or (count == best[0] and total < best[1]):
                best = (count, total, choice)
    assert best is not None
    best_choice: list[int | None] = best[2]
    selected = [(o, o.images[pick]) for o, pick in zip(observations, best_choice, strict=True) if pick is not None]
    for o, pick in zip(observations, best_choice, strict=True):
        if pick is None:
            reasons[o.name] = "image detection disagrees with the other poses"
    if len(selected) < cfg.min_poses:
        raise failure(f"coarse stage: only {len(selected)} board poses agree, need at least {cfg.min_poses}")
    _check_geometry([o for o, _ in selected], cfg)
    lidar = np.concatenate([o.cloud.centres_lidar for o, _ in selected])
    cam = np.concatenate([h.centres_cam for _, h in selected])
    pixels = np.concatenate([h.centres_px for _, h in selected])
    T_kabsch = kabsch(lidar, cam)
    kabsch_rms = float(np.sqrt(np.mean(np.sum((transform_points(T_kabsch, lidar) - cam) ** 2, axis=1))))
    T = _pnp(lidar, pixels, K, T_kabsch)
    # drop poses whose centres reproject much worse than the rest (a wrong hole, a blurred rim), refit
    pose_rms = np.array([_reprojection_rms(T, o.cloud, h, K) for o, h in selected])
    limit = max(cfg.max_pose_rms_px, 3.0 * float(np.median(pose_rms)))
    if np.any(pose_rms > limit) and int((pose_rms <= limit).sum()) >= cfg.min_poses:
        for (o, _), e in zip(selected, pose_rms, strict=True):
            if e > limit:
                reasons[o.name] = f"hole centres reproject {e:.1f} px off (limit {limit:.1f} px)"
        selected = [sel for sel, e in zip(selected, pose_rms, strict=True) if e <= limit]
        lidar = np.concatenate([o.cloud.centres_lidar for o, _ in selected])
        pixels = np.concatenate([h.centres_px for _, h in selected])
        T = _pnp(lidar, pixels, K, T)
    if cfg.align_rims:
        T = align_rims(selected, K, T, cfg)
    P = transform_points(T, lidar)
    uv = (P[:, :2] / P[:, 2:3]) @ K[:2, :2].T + K[:2, 2]
    rms_px = float(np.sqrt(np.mean(np.sum((uv - pixels) ** 2, axis=1))))
    return CoarseResult(T, T_kabsch, [o.name for o, _ in selected], reasons, kabsch_rms, rms_px)


def align_rims(selected: list[tuple[PoseObservation, ImageDetection]], K: NDArray[np.float64],
               T_start: NDArray[np.float64], cfg: CoarseConfig) -> NDArray[np.float64]:
    """Refine ``T_cam_lidar`` on the hole rims of all poses at once: each image rim pixel's ray meets
    the LiDAR board plane (moved by T) at a point whose distance from the LiDAR hole centre should be
    the hole radius (robust least squares, residuals in metres on the plane)."""
    rays, centres, normals, radius = [], [], [], []
    K_inv = np.linalg.inv(K)
    for obs, hyp in selected:
        n = obs.cloud.T_lidar_board[:3, 2]
        for hole, px in enumerate(hyp.rim_px):
            if len(px) < 8:
                continue
            r = np.column_stack([px, np.ones(len(px))]) @ K_inv.T
            rays.append(r)
            centres.append(np.repeat(obs.cloud.centres_lidar[hole][None], len(px), axis=0))
            normals.append(np.repeat(n[None], len(px), axis=0))
            radius.append(np.full(len(px), obs.cloud.hole_radius_m))
    if len(rays) < 3 * cfg.min_poses:
        return T_start
    ray, C, N, R = (np.concatenate(a) for a in (rays, centres, normals, radius))
    r0, t0 = Rotation.from_matrix(T_start[:3, :3]).as_rotvec(), T_start[:3, 3]

    def residual(x: NDArray[np.float64]) -> NDArray[np.float64]:
        Rm = Rotation.from_rotvec(x[:3]).as_matrix()
        C_cam = C @ Rm.T + x[3:]
        N_cam = N @ Rm.T
        depth = np.einsum("ij,ij->i", N_cam, C_cam) / np.einsum("ij,ij->i", N_cam, ray)
        return np.linalg.norm(ray * depth[:, None] - C_cam, axis=1) - R

    fit = least_squares(residual, np.concatenate([r0, t0]), loss="soft_l1", f_scale=cfg.rim_scale_m)
    if not fit.success:
        return T_start
    return make_transform(Rotation.from_rotvec(fit.x[:3]).as_matrix(), fit.x[3:])


def _pnp(points_lidar: NDArray[np.float64], pixels: NDArray[np.float64], K: NDArray[np.float64],
         T_guess: NDArray[np.float64]) -> NDArray[np.float64]:
    """PnP refinement (Levenberg--Marquardt from ``T_guess``) of LiDAR points onto undistorted pixels."""
    rvec = cv2.Rodrigues(T_guess[:3, :3])[0]
    tvec = T_guess[:3, 3].reshape(3, 1).copy()
    ok, rvec, tvec = cv2.solvePnP(points_lidar, pixels.reshape(-1, 1, 2), K, None, rvec, tvec,
                                  useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    return make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel()) if ok else T_guess
