"""LiDAR edge weights along laser rings (Velas et al. 2014, eq. 1), and intensity steps.

Along each ring, ordered by azimuth, a point in front of its neighbours is an edge::

    X_p = max(r_{p-1} - r_p, r_{p+1} - r_p, 0) ^ 0.5

Rings come from the ``ring`` field, from the scan order (KITTI .bin: consecutive points are
neighbours on a ring; a ring ends where the azimuth wraps or the elevation steps to the next
laser, which in KITTI happens straight ahead), or from clustering elevation angles. Neighbours
further apart in azimuth than ``max_gap_rad`` (missing returns) are not neighbours.

Ranges and azimuths are taken along the ray each point was measured on, from its sensor origin
``origins`` (N,3) when the scan was moved to another instant: from the moved frame's origin a
near point and its far neighbour shift by different angles (parallax), so the gap between them,
and the edge placed in it, would no longer be where the scan saw it. Steps of the return intensity
between neighbours on one surface (road paint) are a second kind of edge
(:func:`intensity_edge_points`). Pure numpy; no I/O.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusionloc.calib.transforms import check_finite, check_shape
from fusionloc.errors import InputError

DEFAULT_MAX_GAP_RAD = np.radians(1.0)


def azimuth_rad(points_lidar: NDArray[np.float64]) -> NDArray[np.float64]:
    """Azimuth atan2(y, x) in (-pi, pi] of LiDAR points (N,3)."""
    return np.arctan2(points_lidar[:, 1], points_lidar[:, 0])


def elevation_rad(points_lidar: NDArray[np.float64]) -> NDArray[np.float64]:
    """Elevation above the x-y plane (rad) of LiDAR points (N,3)."""
    return np.arctan2(points_lidar[:, 2], np.hypot(points_lidar[:, 0], points_lidar[:, 1]))


def rings_from_scan_order(points_lidar: ArrayLike, elevation_break_rad: float = np.radians(0.2)
                          ) -> NDArray[np.int64]:
    """Ring index (N,) of a scan stored in firing order: a new ring starts where the azimuth wraps
    or the elevation of consecutive points differs by more than ``elevation_break_rad``."""
    P = check_shape(points_lidar, (None, 3), "points_lidar")
    breaks = (np.diff(azimuth_rad(P)) < -np.pi) | (np.abs(np.diff(elevation_rad(P))) > elevation_break_rad)
    return np.concatenate([[0], np.cumsum(breaks)]).astype(np.int64)


def rings_from_elevation(points_lidar: ArrayLike, min_separation_rad: float = np.radians(0.25)
                         ) -> NDArray[np.int64]:
    """Ring index (N,) from elevation angles: sorted elevations split where consecutive ones differ
    by more than ``min_separation_rad`` (beams of spinning LiDARs sit at fixed elevations)."""
    P = check_shape(points_lidar, (None, 3), "points_lidar")
    elevation = elevation_rad(P)
    order = np.argsort(elevation, kind="stable")
    breaks = np.diff(elevation[order]) > min_separation_rad
    ring_sorted = np.concatenate([[0], np.cumsum(breaks)])
    rings = np.empty(len(P), dtype=np.int64)
    rings[order] = ring_sorted
    return rings


def ring_neighbours(points_lidar: NDArray[np.float64], rings: NDArray[np.int64], max_gap_rad: float
                    ) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Azimuth order along rings: ``order`` (N,) sorting points by (ring, azimuth) and ``linked``
    (N-1,) true where ``order[i+1]`` is the next neighbour of ``order[i]`` on the same ring."""
    az = azimuth_rad(points_lidar)
    order = np.lexsort((az, rings))
    az_s, ring_s = az[order], rings[order]
    linked = (ring_s[1:] == ring_s[:-1]) & (az_s[1:] - az_s[:-1] <= max_gap_rad)
    return order, linked


def measured_rays(points_lidar: NDArray[np.float64], origins: ArrayLike | None) -> NDArray[np.float64]:
    """Each point's ray (N,3) from its sensor origin (``origins`` (N,3); None: the frame's origin)."""
    if origins is None:
        return points_lidar
    O = check_finite(check_shape(origins, (len(points_lidar), 3), "origins"), "origins")
    return np.asarray(points_lidar - O, dtype=np.float64)


def _ring_ranges(rays: NDArray[np.float64], rings: ArrayLike, max_gap_rad: float
                 ) -> tuple[NDArray[np.int64], NDArray[np.bool_], NDArray[np.float64]]:
    """:func:`ring_neighbours` of the rays (N,3) with checked ``rings``, and their ranges in that order."""
    ring = np.asarray(rings).astype(np.int64, copy=False)
    if ring.shape != (len(rays),):
        raise InputError(f"rings: expected shape ({len(rays)},), got {ring.shape}")
    order, linked = ring_neighbours(rays, ring, max_gap_rad)
    return order, linked, np.linalg.norm(rays, axis=1)[order]


def _ring_jumps(rays: NDArray[np.float64], rings: ArrayLike, max_gap_rad: float, compensate_slope: bool
                ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """Azimuth order of the rays (N,3) and, in that order, ``r_{p-1} - r_p`` and ``r_{p+1} - r_p``
    (0 without a neighbour)."""
    order, linked, r_s = _ring_ranges(rays, rings, max_gap_rad)
    jump_next = np.zeros(len(rays))
    jump_prev = np.zeros(len(rays))
    jump_next[:-1] = np.where(linked, r_s[1:] - r_s[:-1], 0.0)
    jump_prev[1:] = np.where(linked, r_s[:-1] - r_s[1:], 0.0)
    if compensate_slope:
        jump_next, jump_prev = (jump_next + np.minimum(jump_prev, 0.0), jump_prev + np.minimum(jump_next, 0.0))
    return order, jump_prev, jump_next


def edge_weights(points_lidar: ArrayLike, rings: ArrayLike, *, max_gap_rad: float = DEFAULT_MAX_GAP_RAD,
                 compensate_slope: bool = False, origins: ArrayLike | None = None) -> NDArray[np.float64]:
    """Velas eq. 1: edge weight X_p (N,) of every point from its ring neighbours in azimuth order.

    On a surface seen at a grazing angle every point's far neighbour is farther by the range
    slope, so eq. 1 marks whole facades as edges. With ``compensate_slope`` each jump is reduced by
    the drop on the other side (``r_{p+1} - r_p + min(r_{p-1} - r_p, 0)`` and symmetrically):
    zero on a plane, the full jump at a depth discontinuity.
    """
    P = check_finite(check_shape(points_lidar, (None, 3), "points_lidar"), "points_lidar")
    weights = np.zeros(len(P))
    if len(P) < 2:
        return weights
    order, jump_prev, jump_next = _ring_jumps(measured_rays(P, origins), rings, max_gap_rad, compensate_slope)
    weights[order] = np.sqrt(np.maximum(np.maximum(jump_prev, jump_next), 0.0))
    return weights


def edge_boundary_points(points_lidar: ArrayLike, rings: ArrayLike, *, max_gap_rad: float = DEFAULT_MAX_GAP_RAD,
                         compensate_slope: bool = False, origins: ArrayLike | None = None
                         ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Edge weights (N,) as :func:`edge_weights`, and each point moved to where its edge is (N,3).

    An edge point is the last return on the near surface; the depth discontinuity lies between it
    and its far neighbour, so the point is moved (at its own range from its origin) onto the ray
    half way between the two. Points that are no edge stay where they are.
    """
    P = check_finite(check_shape(points_lidar, (None, 3), "points_lidar"), "points_lidar")
    weights = np.zeros(len(P))
    moved = P.copy()
    if len(P) < 2:
        return weights, moved
    rays = measured_rays(P, origins)
    order, jump_prev, jump_next = _ring_jumps(rays, rings, max_gap_rad, compensate_slope)
    best = np.maximum(np.maximum(jump_prev, jump_next), 0.0)
    weights[order] = np.sqrt(best)
    rays_s = rays[order]
    unit = rays_s / np.linalg.norm(rays_s, axis=1, keepdims=True)
    neighbour = unit.copy()
    is_edge = best > 1e-9  # range differences below a nanometre are rounding, not steps
    towards_next = is_edge & (jump_next >= jump_prev)
    towards_prev = is_edge & ~towards_next
    idx = np.flatnonzero(towards_next)
    neighbour[idx] = unit[idx + 1]
    idx = np.flatnonzero(towards_prev)
    neighbour[idx] = unit[idx - 1]
    mid = unit + neighbour
    mid /= np.linalg.norm(mid, axis=1, keepdims=True)
    moved[order] = (P - rays)[order] + mid * np.linalg.norm(rays_s, axis=1, keepdims=True)
    return weights, moved


def intensity_edge_points(points_lidar: ArrayLike, rings: ArrayLike, intensity: ArrayLike, *,
                          min_step: float = 0.3, max_range_step: float = 0.05,
                          max_gap_rad: float = DEFAULT_MAX_GAP_RAD, origins: ArrayLike | None = None
                          ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Reflectance steps along rings: edge weights (K,) and edge points (K,3).

    Ring edges (:func:`edge_weights`) are depth steps, and a spinning LiDAR's rings cross them where
    objects end left and right: they place vertical image edges and say little about a vertical
    shift. Paint on the road (lane lines, crossings) runs obliquely through the image and shows as a
    step in the return's intensity on one surface. Between ring neighbours whose ranges differ by
    less than ``max_range_step`` of the nearer one and whose intensities, divided by the scan's 99th
    percentile, differ by more than ``min_step``, the edge lies between the two points: it is placed
    at their midpoint, with the step (at most 1) as its weight.
    """
    P = check_finite(check_shape(points_lidar, (None, 3), "points_lidar"), "points_lidar")
    I = check_finite(check_shape(intensity, (len(P),), "intensity"), "intensity").astype(np.float64)
    order, linked, r_s = _ring_ranges(measured_rays(P, origins), rings, max_gap_rad)
    scale = float(np.percentile(I, 99)) if len(I) else 0.0
    if len(P) < 2 or scale <= 0:
        return np.zeros(0), np.zeros((0, 3))
    step = np.abs(np.diff(I[order])) / scale
    one_surface = np.abs(np.diff(r_s)) < max_range_step * np.minimum(r_s[1:], r_s[:-1])
    i = np.flatnonzero(linked & one_surface & (step > min_step))
    P_s = P[order]
    return np.minimum(step[i], 1.0), 0.5 * (P_s[i] + P_s[i + 1])


def scan_edges(points_lidar: ArrayLike, rings: ArrayLike | None = None, *, scan_ordered: bool = False,
               max_gap_rad: float = DEFAULT_MAX_GAP_RAD) -> NDArray[np.float64]:
    """Edge weights (N,) with rings from ``rings``, else the scan order, else the elevation angles."""
    P = check_finite(check_shape(points_lidar, (None, 3), "points_lidar"), "points_lidar")
    if rings is None:
        rings = rings_from_scan_order(P) if scan_ordered else rings_from_elevation(P)
    return edge_weights(P, rings, max_gap_rad=max_gap_rad)
