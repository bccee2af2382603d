"""Find the four holes of the calibration board in a camera image.

Undistort; candidate holes are the holes of flat image regions (the board is uniform, whatever
shows through a hole is not) and, when those do not give the board, Hough circles on the grey
image (OpenCV's gradient method runs its own edge detector), each centre refined by an ellipse
fit to the Canny edges on the circle. The four circles that form the board's 2x2 pattern give
the board pose (planar PnP of the known board geometry, refined on the hole rims, checked against
the depth implied by the hole radius and the uniformity of the board material). Pure
numpy/OpenCV; no I/O.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.edges import sobel_magnitude
from fusionloc.calib.target import TargetBoard
from fusionloc.calib.transforms import make_transform, transform_points
from fusionloc.errors import CalibrationError


@dataclass(frozen=True)
class ImageDetectConfig:
    """Distance range of the board (sets the radius range), Hough and pattern tolerances."""

    min_distance_m: float = 1.0
    max_distance_m: float = 6.0
    canny_high: float = 60.0
    accumulator: float = 15.0
    max_candidates: int = 300
    radius_ratio_tol: float = 0.35
    pattern_tol: float = 0.25
    depth_tol: float = 0.25
    max_hypotheses: int = 6
    material_std_max: float = 12.0
    max_patterns: int = 10
    flat_blur_px: float = 1.5
    flat_gradient: float = 0.3
    rim_band_m: float = 0.02


@dataclass(frozen=True)
class ImageDetection:
    """Hole centres (4,2) in undistorted pixels and radii (4,) px, order TL, TR, BL, BR; the board
    pose ``T_cam_board`` from planar PnP; hole centres in the camera frame (4,3), metres; the
    relative mismatch with the board's pattern, the grey-level spread on the board material
    around the holes (a flat board is uniform), and per hole the edge pixels (K,2) on its rim."""

    centres_px: NDArray[np.float64]
    radii_px: NDArray[np.float64]
    T_cam_board: NDArray[np.float64]
    centres_cam: NDArray[np.float64]
    pattern_error: float = 0.0
    material_std: float = 0.0
    rim_px: tuple[NDArray[np.float64], ...] = ()


def _refine_centre(edges: NDArray[np.uint8], x: float, y: float, r: float) -> tuple[float, float, float]:
    """Ellipse fit to the edge pixels within 20 % of the Hough circle; falls back to the circle."""
    h, w = edges.shape
    x0, x1 = max(int(x - 1.3 * r), 0), min(int(x + 1.3 * r) + 1, w)
    y0, y1 = max(int(y - 1.3 * r), 0), min(int(y + 1.3 * r) + 1, h)
    ys, xs = np.nonzero(edges[y0:y1, x0:x1])
    xs = xs + x0
    ys = ys + y0
    ring = np.abs(np.hypot(xs - x, ys - y) - r) < 0.2 * r
    if ring.sum() < 12:
        return x, y, r
    (cx, cy), (a, b), _ = cv2.fitEllipse(np.stack([xs[ring], ys[ring]], axis=1).astype(np.float32))
    if not (abs(cx - x) < 0.3 * r and abs(cy - y) < 0.3 * r and 0.5 * r < (a + b) / 4.0 < 1.5 * r):
        return x, y, r
    return float(cx), float(cy), float((a + b) / 4.0)


def _candidates(grey: NDArray[np.uint8], edges: NDArray[np.uint8], r_min: float, r_max: float,
                cfg: ImageDetectConfig) -> NDArray[np.float64]:
    """Hough circles (M,3) x, y, r with a low vote threshold (the holes are rarely the strongest
    circles in clutter), each refined twice by the ellipse fit, duplicates merged."""
    circles = cv2.HoughCircles(grey, cv2.HOUGH_GRADIENT, dp=1, minDist=max(r_min / 2, 2), param1=cfg.canny_high,
                               param2=cfg.accumulator, minRadius=max(int(r_min), 3), maxRadius=int(np.ceil(r_max)))
    if circles is None:
        return np.zeros((0, 3))
    refined = []
    for x, y, r in circles[0, : cfg.max_candidates].astype(np.float64):
        for _ in range(2):
            x, y, r = _refine_centre(edges, x, y, r)
        refined.append((x, y, r))
    kept: list[tuple[float, float, float]] = []
    for x, y, r in refined:
        if all(np.hypot(x - kx, y - ky) > 0.25 * min(r, kr) for kx, ky, kr in kept):
            kept.append((x, y, r))
    return np.array(kept)


def _region_holes(grey: NDArray[np.uint8], cfg: ImageDetectConfig, min_area_px: float
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Holes of flat image regions: the board is a large region of near-zero gradient, and each
    hole, whatever shows through it (sky, a facade, textured asphalt of the same grey), is a hole
    in that region. Returns ellipse circles (M,3) x, y, r and their contour pixels (K,2)."""
    smooth = np.asarray(cv2.GaussianBlur(grey.astype(np.float32), (0, 0), cfg.flat_blur_px), dtype=np.float32)
    flat = (sobel_magnitude(smooth) / 8.0 < cfg.flat_gradient).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(flat, connectivity=4)
    circles, rims = [], []
    for c in range(1, count):
        if stats[c, cv2.CC_STAT_AREA] < min_area_px:
            continue
        x0, y0, w, h = (int(v) for v in stats[c, :4])
        region = (labels[y0:y0 + h, x0:x0 + w] == c).astype(np.uint8)
        contours, hierarchy = cv2.findContours(region, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
        for contour, link in zip(contours, hierarchy[0], strict=True):
            if link[3] < 0 or len(contour) < 20:
                continue
            (x, y), (a, b), _ = cv2.fitEllipse(contour)
            circles.append((x + x0, y + y0, (a + b) / 4.0))
            rims.append(contour[:, 0, :].astype(np.float64) + (x0, y0))
    if not circles:
        return np.zeros((0, 3)), np.zeros((0, 2))
    return np.array(circles), np.concatenate(rims)


def _pattern_error(c: NDArray[np.float64], r: NDArray[np.float64], target: TargetBoard) -> float:
    """Relative mismatch of 4 ordered centres (TL, TR, BL, BR) with the board's 2x2 pattern, the
    scale taken from the radii (perspective makes up to ~20 % at strong tilts)."""
    r_mean = float(r.mean())
    sx = target.hole_spacing_x_m / target.hole_radius_m * r_mean
    sy = target.hole_spacing_y_m / target.hole_radius_m * r_mean
    tl, tr, bl, br = c
    errs = [
        abs(np.linalg.norm(tr - tl) - sx) / sx, abs(np.linalg.norm(br - bl) - sx) / sx,
        abs(np.linalg.norm(bl - tl) - sy) / sy, abs(np.linalg.norm(br - tr) - sy) / sy,
        np.linalg.norm((tl + br) - (tr + bl)) / min(sx, sy),  # a parallelogram
    ]
    return float(max(errs))


def _material_std(grey: NDArray[np.uint8], camera: CameraModel, T_cam_board: NDArray[np.float64],
                  target: TargetBoard) -> float:
    """Grey-level standard deviation of the image on the board material: rings at 1.25 and 1.5
    hole radii around each hole (inside the board for any valid board geometry) and the centre."""
    ang = np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False)
    unit = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)
    rings = [c + f * target.hole_radius_m * unit for c in target.hole_centers_board() for f in (1.25, 1.5)]
    pts = np.concatenate(rings + [np.zeros((1, 3))])
    pts = pts[target.contains_board_xy(pts[:, :2])]
    uv = camera.undistorted().project(transform_points(T_cam_board, pts))
    col = np.round(uv[:, 0]).astype(int, copy=False) if np.all(np.isfinite(uv)) else None
    if col is None:
        return float("inf")
    row = np.round(uv[:, 1]).astype(int)
    inside = (col >= 0) & (col < grey.shape[1]) & (row >= 0) & (row < grey.shape[0])
    if inside.mean() < 0.9:
        return float("inf")
    return float(np.std(grey[row[inside], col[inside]].astype(np.float64)))


def _hole_rims_px(camera: CameraModel, T_cam_board: NDArray[np.float64], target: TargetBoard,
                  samples: int = 48) -> NDArray[np.float64]:
    """Projected rims (4, samples, 2) of the holes in undistorted pixels."""
    ang = np.linspace(0.0, 2.0 * np.pi, samples, endpoint=False)
    unit = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1) * target.hole_radius_m
    rims = np.concatenate([c + unit for c in target.hole_centers_board()])
    return camera.undistorted().project(transform_points(T_cam_board, rims)).reshape(4, samples, 2)


def _board_xy(edge_xy: NDArray[np.float64], K: NDArray[np.float64], T_cam_board: NDArray[np.float64]
              ) -> NDArray[np.float64]:
    """Board-plane coordinates (N,2) of undistorted pixels (N,2) through the plane's homography."""
    H = K @ np.column_stack([T_cam_board[:3, 0], T_cam_board[:3, 1], T_cam_board[:3, 3]])
    q = np.column_stack([edge_xy, np.ones(len(edge_xy))]) @ np.linalg.inv(H).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[:, :2] / q[:, 2:3]


def _rim_pixels(edge_xy: NDArray[np.float64], camera: CameraModel, T_cam_board: NDArray[np.float64],
                target: TargetBoard, band_m: float) -> tuple[NDArray[np.float64], ...]:
    """Per hole, the edge pixels (K,2) that map onto the board plane within ``band_m`` of its rim."""
    xy = _board_xy(edge_xy, camera.K, T_cam_board)
    holes = target.hole_centers_board()[:, :2]
    return tuple(edge_xy[np.abs(np.linalg.norm(xy - c, axis=1) - target.hole_radius_m) < band_m] for c in holes)


def _refine_pose(edge_xy: NDArray[np.float64], camera: CameraModel, T_cam_board: NDArray[np.float64],
                 target: TargetBoard, band_m: float, iterations: int = 3) -> NDArray[np.float64]:
    """Refine the board pose: per hole, fit an ellipse to the edge pixels that map (through the
    board plane's homography) within ``band_m`` of the hole rim, shift its centre by the
    perspective offset between the projected circle's centre and the centre of the ellipse
    through the projected rim, and solve PnP again (holes with too few rim pixels are left out;
    at least three are needed)."""
    holes_board = target.hole_centers_board()
    for _ in range(iterations):
        rims = _hole_rims_px(camera, T_cam_board, target)
        centres_px = camera.undistorted().project(transform_points(T_cam_board, holes_board))
        if not np.all(np.isfinite(rims)):
            return T_cam_board
        xy = _board_xy(edge_xy, camera.K, T_cam_board)
        used, fitted = [], []
        for hole, (rim, centre) in enumerate(zip(rims, centres_px, strict=True)):
            off_rim = np.abs(np.linalg.norm(xy - holes_board[hole, :2], axis=1) - target.hole_radius_m)
            near = edge_xy[off_rim < band_m]
            if len(near) < max(12, 0.3 * len(rim)):
                continue
            (ex, ey), _, _ = cv2.fitEllipse(near.astype(np.float32))
            (px, py), _, _ = cv2.fitEllipse(rim.astype(np.float32))
            used.append(hole)
            fitted.append([ex + centre[0] - px, ey + centre[1] - py])
        if len(used) < 3:
            return T_cam_board
        rvec = cv2.Rodrigues(T_cam_board[:3, :3])[0]
        tvec = T_cam_board[:3, 3].reshape(3, 1).copy()
        ok, rvec, tvec = cv2.solvePnP(holes_board[used], np.array(fitted).reshape(-1, 1, 2), camera.K, None,
                                      rvec, tvec, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            return T_cam_board
        T_cam_board = make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())
    return T_cam_board


def _order_pattern(c: NDArray[np.float64]) -> NDArray[np.int64]:
    """Indices of 4 centres (4,2) ordered TL, TR, BL, BR (image rows grow downwards)."""
    by_row = np.argsort(c[:, 1])
    top, bottom = by_row[:2], by_row[2:]
    return np.concatenate([top[np.argsort(c[top, 0])], bottom[np.argsort(c[bottom, 0])]])


def _match_patterns(cand: NDArray[np.float64], edges: NDArray[np.uint8], target: TargetBoard,
                    cfg: ImageDetectConfig) -> list[tuple[float, NDArray[np.float64]]]:
    """Candidate 2x2 patterns (mismatch, circles (4,3) ordered TL TR BL BR), best first.

    Any corner ``a`` with two neighbours ``b``, ``c`` at about one hole spacing, roughly at right
    angles, predicts the fourth hole at ``b + c - a`` (a parallelogram); the nearest circle there
    completes the pattern, or, when Hough missed that hole, the ellipse fit seeded there.
    """
    xy, r = cand[:, :2], cand[:, 2]
    ratio = 1.0 + cfg.radius_ratio_tol
    s_min = min(target.hole_spacing_x_m, target.hole_spacing_y_m) / target.hole_radius_m
    s_max = max(target.hole_spacing_x_m, target.hole_spacing_y_m) / target.hole_radius_m
    dist = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    similar = np.maximum(r[:, None], r[None]) / np.minimum(r[:, None], r[None]) <= ratio
    found: dict[tuple[float, ...], tuple[float, NDArray[np.float64]]] = {}
    for a in range(len(cand)):
        near = np.flatnonzero(similar[a] & (dist[a] > 0.7 * s_min * r[a]) & (dist[a] < 1.3 * s_max * r[a]))
        for b, c in itertools.combinations(near.tolist(), 2):
            u, v = xy[b] - xy[a], xy[c] - xy[a]
            cos = float(u @ v) / (np.linalg.norm(u) * np.linalg.norm(v))
            if abs(cos) > 0.6:
                continue
            guess = xy[b] + xy[c] - xy[a]
            trial = np.stack([cand[a], cand[b], cand[c], [guess[0], guess[1], r[[a, b, c]].mean()]])
            trial = trial[_order_pattern(trial[:, :2])]
            if _pattern_error(trial[:, :2], trial[:, 2], target) > cfg.pattern_tol:
                continue
            d_guess = np.linalg.norm(xy - guess, axis=1)
            k = int(np.argmin(d_guess))
            if d_guess[k] < 0.3 * r[a] and similar[a, k]:
                fourth = cand[k]
            else:
                x, y, rr = guess[0], guess[1], float(r[[a, b, c]].mean())
                for _ in range(2):
                    x, y, rr = _refine_centre(edges, x, y, rr)
                fourth = np.array([x, y, rr])
            circles = np.stack([cand[a], cand[b], cand[c], fourth])
            circles = circles[_order_pattern(circles[:, :2])]
            err = _pattern_error(circles[:, :2], circles[:, 2], target)
            key = tuple(np.round(np.sort(circles[:, :2].ravel()), 0))
            if err <= cfg.pattern_tol and err < found.get(key, (np.inf,))[0]:
                found[key] = (err, circles)
    return sorted(found.values(), key=lambda item: item[0])


def detect_board_image(image: NDArray[np.uint8], camera: CameraModel, target: TargetBoard,
                       config: ImageDetectConfig | None = None) -> list[ImageDetection]:
    """Hypotheses of the board's holes in ``image`` (H,W[,3]), best pattern first (shadows and
    facades can mimic the pattern: the coarse stage picks the one consistent across poses).

    Raises :class:`CalibrationError` with the reason when no hypothesis survives the checks.
    """
    cfg = config or ImageDetectConfig()
    undistorted = np.asarray(camera.undistort_image(np.asarray(image)))
    grey_any = undistorted if undistorted.ndim == 2 else np.asarray(cv2.cvtColor(undistorted, cv2.COLOR_BGR2GRAY))
    if grey_any.dtype != np.uint8:
        grey_any = np.asarray(cv2.normalize(grey_any, None, 0, 255, cv2.NORM_MINMAX))
    grey: NDArray[np.uint8] = grey_any.astype(np.uint8, copy=False)
    regions, rim_xy = _region_holes(grey, cfg, 4.0 * np.pi * (camera.K[0, 0] * target.hole_radius_m
                                                                / cfg.max_distance_m) ** 2)
    grey = np.asarray(cv2.GaussianBlur(grey, (5, 5), 1.0), dtype=np.uint8)
    f = float(camera.K[0, 0])
    r_min = f * target.hole_radius_m / cfg.max_distance_m
    r_max = f * target.hole_radius_m / cfg.min_distance_m
    edges = np.asarray(cv2.Canny(grey, cfg.canny_high / 2, cfg.canny_high), dtype=np.uint8)
    regions = regions[(regions[:, 2] >= r_min) & (regions[:, 2] <= r_max)]
    hypotheses = _hypotheses(_match_patterns(regions, edges, target, cfg), grey, edges, rim_xy, camera, target, cfg)
    if hypotheses:
        return hypotheses
    cand = _candidates(grey, edges, r_min, r_max, cfg)
    if len(cand) < 4:
        raise CalibrationError(f"image: found {len(regions)} holes in flat regions and {len(cand)} circles of "
                               f"radius {r_min:.0f}-{r_max:.0f} px, need the board's 4 holes")
    patterns = _match_patterns(cand, edges, target, cfg)
    if not patterns:
        raise CalibrationError(f"image: {len(cand)} circles but none form the board's 2x2 hole pattern "
                               f"within {cfg.pattern_tol:.0%}")
    hypotheses = _hypotheses(patterns, grey, edges, rim_xy, camera, target, cfg)
    if not hypotheses:
        raise CalibrationError(f"image: {len(patterns)} 2x2 circle patterns, none with a consistent board pose "
                               "(board material not uniform, or hole radii disagree with the pattern's depth)")
    return hypotheses


def _hypotheses(patterns: list[tuple[float, NDArray[np.float64]]], grey: NDArray[np.uint8],
                edges: NDArray[np.uint8], rim_xy: NDArray[np.float64], camera: CameraModel, target: TargetBoard,
                cfg: ImageDetectConfig) -> list[ImageDetection]:
    """Board poses of the candidate patterns that pass the depth and material checks, best first."""
    f = float(camera.K[0, 0])
    holes_board = target.hole_centers_board()
    hypotheses: list[ImageDetection] = []
    edge_xy = np.concatenate([np.flip(np.argwhere(edges > 0), axis=1).astype(np.float64), rim_xy])
    screened = []
    for err, circles in patterns:
        ok, rvec, tvec = cv2.solvePnP(holes_board, np.ascontiguousarray(circles[:, :2]).reshape(-1, 1, 2),
                                      camera.K, None, flags=cv2.SOLVEPNP_IPPE)
        if ok and tvec[2, 0] > 0:
            T_cam_board = make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())
            screened.append((_material_std(grey, camera, T_cam_board, target), err, circles, T_cam_board))
    screened.sort(key=lambda item: item[0])
    for _, err, circles, T_initial in screened[: cfg.max_patterns]:
        T_cam_board = _refine_pose(edge_xy, camera, T_initial, target, cfg.rim_band_m)
        centres_cam = transform_points(T_cam_board, holes_board)
        if not np.all(centres_cam[:, 2] > 0):
            continue
        centres = camera.undistorted().project(centres_cam)
        radii = circles[:, 2]
        depth_from_radius = f * target.hole_radius_m / radii
        rel = np.abs(centres_cam[:, 2] - depth_from_radius) / np.abs(centres_cam[:, 2])
        if rel.max() > cfg.depth_tol:
            continue
        spread = _material_std(grey, camera, T_cam_board, target)
        if spread > cfg.material_std_max:
            continue
        if any(np.abs(h.centres_px - centres).max() < 2.0 for h in hypotheses):
            continue
        hypotheses.append(ImageDetection(centres, radii, T_cam_board, centres_cam, err, spread,
                                         _rim_pixels(edge_xy, camera, T_cam_board, target, cfg.rim_band_m)))
    hypotheses.sort(key=lambda h: h.material_std)
    return hypotheses[: cfg.max_hypotheses]
