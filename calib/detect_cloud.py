"""Find the calibration board and its four holes in the accumulated LiDAR scans of one still pose.

Plane RANSAC (Open3D ``segment_plane``) on the points within the working range, one plane after
another, each split into clusters (DBSCAN); the board is the cluster whose in-plane extent fits
the board. Hole rims come from range discontinuities along the rings: where a ring leaves the
board for a farther surface, the edge lies on the board plane where the ray half way between the
two returns meets it. Circles of the hole radius are fitted to the rim points in the plane with
scikit-image RANSAC (``CircleModel``); the four holes are checked for radius and spacing, and
the board's 2x2 pattern is finally fitted to all rim points at once. Pure numpy/Open3D/skimage;
no I/O.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from skimage.measure import CircleModel, ransac

from fusionloc.calib.lidar_edges import DEFAULT_MAX_GAP_RAD, ring_neighbours
from fusionloc.calib.target import TargetBoard
from fusionloc.calib.transforms import check_finite, check_shape, make_transform
from fusionloc.errors import CalibrationError, InputError
from fusionloc.rng import RngLike, as_generator

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CloudDetectConfig:
    """Working range, plane/cluster and circle-fit settings (metres)."""

    min_distance_m: float = 1.0
    max_distance_m: float = 6.0
    plane_threshold_m: float = 0.04
    max_planes: int = 10
    plane_iterations: int = 500
    cluster_eps_m: float = 0.3
    min_board_points: int = 30
    extent_tol: float = 0.3
    jump_m: float = 0.2
    circle_residual_m: float = 0.02
    radius_tol: float = 0.2
    spacing_tol_m: float = 0.06
    centre_tol_m: float = 0.05
    search_angle_deg: float = 20.0
    search_offset_m: float = 0.2
    min_rim_points: int = 5
    ransac_trials: int = 300
    max_gap_rad: float = DEFAULT_MAX_GAP_RAD


@dataclass(frozen=True)
class CloudDetection:
    """Hole centres (4,3) in the LiDAR frame, order TL, TR, BL, BR (as seen from the sensors, up =
    LiDAR +z); the board pose ``T_lidar_board`` (z = plane normal away from the sensor); the rim
    points (M,3) used, the number of board points and the hole radius."""

    centres_lidar: NDArray[np.float64]
    T_lidar_board: NDArray[np.float64]
    rim_points: NDArray[np.float64]
    board_points: int
    hole_radius_m: float = 0.0


@contextmanager
def _open3d_single_thread() -> Iterator[None]:
    """Open3D's plane RANSAC runs its iterations as parallel tasks whose order, and so the samples
    drawn from the seeded generator and the iteration at which it stops early, change from run to
    run; on one thread the result is a function of the seed. The previous thread limit is restored."""
    previous = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(previous)


def _board_cluster(points: NDArray[np.float64], all_points: NDArray[np.float64], target: TargetBoard,
                   cfg: CloudDetectConfig) -> tuple[NDArray[np.int64], str]:
    """Indices into ``all_points`` of the board's points and, when none fits, the reason. Planes and
    clusters are searched in ``points`` (one scan); the segment whose extent is closest to the
    board's collects every point of ``all_points`` near its plane and next to its points."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    remaining = np.arange(len(points))
    diag = float(np.hypot(target.width_m, target.height_m))
    reasons = []
    candidates: list[tuple[float, NDArray[np.int64]]] = []
    for _ in range(cfg.max_planes):
        if len(remaining) < cfg.min_board_points:
            break
        sub = cloud.select_by_index(remaining.tolist())
        with _open3d_single_thread():
            _, plane_inliers = sub.segment_plane(cfg.plane_threshold_m, 3, cfg.plane_iterations)
        inliers = remaining[np.asarray(plane_inliers, dtype=np.int64)]
        if len(inliers) < cfg.min_board_points:
            break
        labels = np.asarray(cloud.select_by_index(inliers.tolist()).cluster_dbscan(cfg.cluster_eps_m, 5))
        for label in range(labels.max(initial=-1) + 1):
            member = inliers[labels == label]
            if len(member) < cfg.min_board_points:
                continue
            centred = points[member] - points[member].mean(axis=0)
            _, _, vt = np.linalg.svd(centred, full_matrices=False)
            span = centred @ vt[:2].T
            extent = span.max(axis=0) - span.min(axis=0)
            low = (1.0 - cfg.extent_tol) * min(target.width_m, target.height_m)
            if extent[0] <= diag * (1.0 + cfg.extent_tol) and extent[1] >= low * 0.5 and extent[0] >= low:
                # back to all points: those near this segment's plane fit and next to its voxels
                centre = points[member].mean(axis=0)
                dist, _ = cKDTree(points[member]).query(all_points, k=1, distance_upper_bound=cfg.cluster_eps_m)
                on_plane = np.abs((all_points - centre) @ vt[2]) < cfg.plane_threshold_m
                mismatch = abs(extent[0] - max(target.width_m, target.height_m)) + abs(
                    extent[1] - min(target.width_m, target.height_m))
                candidates.append((mismatch, np.flatnonzero(np.isfinite(dist) & on_plane)))
                continue
            reasons.append(f"{extent[0]:.2f}x{extent[1]:.2f} m")
        remaining = np.setdiff1d(remaining, inliers, assume_unique=True)
    if candidates:  # the segment whose extent is closest to the board's
        return min(candidates, key=lambda c: c[0])[1], ""
    seen = ", ".join(reasons[:4]) if reasons else "none"
    return np.zeros(0, dtype=np.int64), (f"no plane segment of the board's size {target.width_m}x{target.height_m} m "
                                         f"within {cfg.min_distance_m}-{cfg.max_distance_m} m (segments seen: {seen})")


def _plane_frame(board: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(centroid (3,), rotation (3,3) with columns right, down, normal away from the sensor)."""
    centroid = board.mean(axis=0)
    _, _, vt = np.linalg.svd(board - centroid, full_matrices=False)
    normal = vt[2] if vt[2] @ centroid > 0 else -vt[2]
    down = np.array([0.0, 0.0, -1.0]) - normal * (-normal[2])
    if np.linalg.norm(down) < 1e-3:
        raise CalibrationError("cloud: the board plane is horizontal; expected an upright board")
    down /= np.linalg.norm(down)
    right = np.cross(down, normal)
    return centroid, np.column_stack([right, down, normal])


def _rim_points(scans: list[tuple[NDArray[np.float64], NDArray[np.int64]]], on_board: list[NDArray[np.bool_]],
                centroid: NDArray[np.float64], normal: NDArray[np.float64], cfg: CloudDetectConfig
                ) -> NDArray[np.float64]:
    """Board-edge points (M,3) on the board plane. Where a ring steps from the board to a return
    farther by more than ``jump_m``, the edge is where the bisector of the two rays meets the
    plane; where it steps into missing returns (a hole onto the sky or dark glass), where the ray
    half an azimuth step beyond the last board return does."""
    rims = []
    for (P, rings), board in zip(scans, on_board, strict=True):
        order, linked = ring_neighbours(P, rings, cfg.max_gap_rad)
        a, b = order[:-1], order[1:]
        r = np.linalg.norm(P, axis=1)
        az = np.arctan2(P[:, 1], P[:, 0])
        same_ring = rings[a] == rings[b]
        jump = linked & ((board[a] & ~board[b] & (r[b] - r[a] > cfg.jump_m))
                         | (board[b] & ~board[a] & (r[a] - r[b] > cfg.jump_m)))
        rays = [P[a[jump]] / r[a[jump], None] + P[b[jump]] / r[b[jump], None]]
        steps = (az[b] - az[a])[linked]
        if steps.size:
            half = 0.5 * float(np.median(steps))
            gap = same_ring & ~linked
            for idx, sign in ((a[gap & board[a]], 1.0), (b[gap & board[b]], -1.0)):
                el = np.arctan2(P[idx, 2], np.hypot(P[idx, 0], P[idx, 1]))
                ang = az[idx] + sign * half
                rays.append(np.stack([np.cos(el) * np.cos(ang), np.cos(el) * np.sin(ang), np.sin(el)], axis=1))
        d = np.concatenate(rays)
        t = (centroid @ normal) / (d @ normal)
        rims.append(d * t[:, None])
    return np.concatenate(rims) if rims else np.zeros((0, 3))


def _rotate(holes_xy: NDArray[np.float64], angle: float) -> NDArray[np.float64]:
    c, s = np.cos(angle), np.sin(angle)
    return holes_xy @ np.array([[c, s], [-s, c]])


def _place_pattern(xy: NDArray[np.float64], holes_xy: NDArray[np.float64], radius: float,
                   cfg: CloudDetectConfig) -> NDArray[np.float64]:
    """Hole centres (4,2) of the in-plane placement (offset, angle) of the 2x2 pattern that puts
    the most edge points within ``circle_residual_m`` of a hole rim (grid search, coarse then fine)."""

    def best_on(angles: NDArray[np.float64], shifts: NDArray[np.float64], around: NDArray[np.float64]
                ) -> tuple[float, NDArray[np.float64], int]:
        grid = around + np.stack(np.meshgrid(shifts, shifts, indexing="ij"), axis=-1).reshape(-1, 2)
        best = (0.0, around, -1)
        for angle in angles:
            centres = _rotate(holes_xy, angle)
            # (offsets, points, holes): distance of each point to each shifted rim
            rel = xy[None, :, None, :] - grid[:, None, None, :] - centres[None, None, :, :]
            off_rim = np.abs(np.sqrt(np.einsum("opkd,opkd->opk", rel, rel)) - radius).min(axis=2)
            counts = (off_rim < cfg.circle_residual_m).sum(axis=1)
            k = int(np.argmax(counts))
            if counts[k] > best[2]:
                best = (float(angle), grid[k], int(counts[k]))
        return best

    step_deg, step_m = 4.0, 0.04
    angles = np.radians(np.arange(-cfg.search_angle_deg, cfg.search_angle_deg + 1e-9, step_deg))
    shifts = np.arange(-cfg.search_offset_m, cfg.search_offset_m + 1e-9, step_m)
    angle, offset, _ = best_on(angles, shifts, np.zeros(2))
    fine_angles = angle + np.radians(np.arange(-step_deg, step_deg + 1e-9, 1.0))
    angle, offset, _ = best_on(fine_angles, np.arange(-step_m, step_m + 1e-9, 0.01), offset)
    return _rotate(holes_xy, angle) + offset


def _fit_pattern(xy: NDArray[np.float64], labels: NDArray[np.int64], holes_xy: NDArray[np.float64],
                 centres0: NDArray[np.float64], radius: float) -> NDArray[np.float64]:
    """Fit the rigid 2x2 hole pattern (offset, in-plane angle) to rim points labelled by hole."""
    offset0 = (centres0 - holes_xy).mean(axis=0)

    def residual(x: NDArray[np.float64]) -> NDArray[np.float64]:
        c, s = np.cos(x[2]), np.sin(x[2])
        centres = holes_xy @ np.array([[c, s], [-s, c]]) + x[:2]
        return np.linalg.norm(xy - centres[labels], axis=1) - radius

    x = least_squares(residual, np.array([offset0[0], offset0[1], 0.0]), loss="soft_l1", f_scale=0.01).x
    c, s = np.cos(x[2]), np.sin(x[2])
    return holes_xy @ np.array([[c, s], [-s, c]]) + x[:2]


def detect_board_cloud(scans: list[tuple[NDArray[np.float64], NDArray[np.int64]]], target: TargetBoard,
                       config: CloudDetectConfig | None = None, *, rng: RngLike = 0) -> CloudDetection:
    """Detect the board and its holes in the scans (points (N,3), rings (N,)) of one still pose.

    Raises :class:`CalibrationError` with the reason when the board or its holes are not found.
    """
    cfg = config or CloudDetectConfig()
    gen = as_generator(rng)
    o3d.utility.random.seed(int(gen.integers(0, 2**31 - 1)))
    checked = []
    for i, (P, rings) in enumerate(scans):
        P = check_finite(check_shape(P, (None, 3), f"scan {i} points"), f"scan {i} points")
        ring = np.asarray(rings).astype(np.int64)
        if ring.shape != (len(P),):
            raise InputError(f"scan {i} rings: expected shape ({len(P)},), got {ring.shape}")
        checked.append((P, ring))
    if not checked or sum(len(P) for P, _ in checked) == 0:
        raise CalibrationError("cloud: the scans are empty")
    allpts = np.concatenate([P for P, _ in checked])
    rng_m = np.linalg.norm(allpts, axis=1)
    window = np.flatnonzero((rng_m >= cfg.min_distance_m) & (rng_m <= cfg.max_distance_m))
    middle = checked[len(checked) // 2][0]
    r_mid = np.linalg.norm(middle, axis=1)
    search = middle[(r_mid >= cfg.min_distance_m) & (r_mid <= cfg.max_distance_m)]
    member, reason = _board_cluster(search, allpts[window], target, cfg)
    if not len(member):
        raise CalibrationError(f"cloud: {reason}")
    board_idx = window[member]
    centroid, R_plane = _plane_frame(allpts[board_idx])
    normal = R_plane[:, 2]
    mask = np.zeros(len(allpts), dtype=bool)
    mask[board_idx] = True
    bounds = np.cumsum([0] + [len(P) for P, _ in checked])
    on_board = [mask[bounds[i]:bounds[i + 1]] for i in range(len(checked))]
    rim = _rim_points(checked, on_board, centroid, normal, cfg)
    xy = (rim - centroid) @ R_plane[:, :2]
    R = target.hole_radius_m
    holes_xy = target.hole_centers_board()[:, :2]
    placed = _place_pattern(xy, holes_xy, R, cfg)
    circles, labels = [], np.full(len(xy), -1)
    missing = []
    for hole, expected_xy in enumerate(placed):
        # look for each hole near where the placed pattern puts it
        idx = np.flatnonzero(np.abs(np.linalg.norm(xy - expected_xy, axis=1) - R) < cfg.centre_tol_m)

        def plausible(model: CircleModel, *_: object, centre: NDArray[np.float64] = expected_xy) -> bool:
            return (abs(model.radius - R) < cfg.radius_tol * R
                    and float(np.linalg.norm(np.asarray(model.center) - centre)) < cfg.centre_tol_m)

        model, inliers = None, None
        if len(idx) >= cfg.min_rim_points:
            with warnings.catch_warnings():  # "no inliers" is reported below, per hole
                warnings.simplefilter("ignore", UserWarning)
                model, inliers = ransac(xy[idx], CircleModel, min_samples=3,
                                        residual_threshold=cfg.circle_residual_m, max_trials=cfg.ransac_trials,
                                        rng=gen, is_model_valid=plausible)
        if model is None or inliers is None or inliers.sum() < cfg.min_rim_points:
            missing.append(("TL", "TR", "BL", "BR")[hole])
            continue
        circles.append(np.asarray(model.center, dtype=np.float64))
        labels[idx[inliers]] = hole
    if missing:
        raise CalibrationError(f"cloud: hole(s) {', '.join(missing)} not found: too few board-edge points on a "
                               f"circle of radius {R:.2f} m ({len(rim)} edge points, {len(board_idx)} board points)")
    centres = np.array(circles)
    expected = np.linalg.norm(holes_xy[:, None] - holes_xy[None], axis=2)
    found = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    mismatch = float(np.abs(found - expected).max())
    if mismatch > cfg.spacing_tol_m:
        raise CalibrationError(f"cloud: the 4 circles found do not match the hole spacing "
                               f"(off by {mismatch * 100:.0f} cm > {cfg.spacing_tol_m * 100:.0f} cm)")
    used = labels >= 0
    centres = _fit_pattern(xy[used], labels[used], holes_xy, centres, R)
    centres_lidar = centroid + centres @ R_plane[:, :2].T
    # board frame: origin at the board centre (the pattern centre), axes right, down, normal
    T_lidar_board = make_transform(R_plane, centres_lidar.mean(axis=0))
    return CloudDetection(centres_lidar, T_lidar_board, rim[used], int(len(board_idx)), R)
