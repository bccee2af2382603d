import numpy as np
import pytest

from fusionloc.calib.lidar_edges import (
    edge_boundary_points,
    edge_weights,
    intensity_edge_points,
    rings_from_elevation,
    rings_from_scan_order,
    scan_edges,
)
from fusionloc.errors import InputError


def ring_points(ranges, elevation_rad, az_rad):
    return np.stack([ranges * np.cos(elevation_rad) * np.cos(az_rad),
                     ranges * np.cos(elevation_rad) * np.sin(az_rad),
                     ranges * np.sin(elevation_rad)], axis=1)


def test_edge_weight_formula_on_one_ring():
    ranges = np.array([5.0, 5.0, 2.0, 2.0, 5.0, 4.0])
    az = np.radians(np.arange(6) * 0.5)
    P = ring_points(ranges, np.zeros(6), az)
    shuffled = np.random.default_rng(0).permutation(6)
    X = edge_weights(P[shuffled], np.zeros(6, int))
    expected = np.sqrt([0.0, 0.0, 3.0, 3.0, 0.0, 1.0])
    np.testing.assert_allclose(X, expected[shuffled], atol=1e-9)


def test_gap_in_azimuth_breaks_neighbours():
    P = ring_points(np.array([5.0, 2.0]), np.zeros(2), np.radians([0.0, 5.0]))
    np.testing.assert_allclose(edge_weights(P, np.zeros(2, int)), 0.0)


def test_rings_from_scan_order_and_elevation():
    az = np.radians(np.linspace(-179, 179, 100))
    rings_true = np.repeat([0, 1, 2], 100)
    el = np.radians(np.array([-2.0, 0.0, 2.0]))[rings_true]
    P = ring_points(np.full(300, 10.0), el, np.tile(az, 3))
    np.testing.assert_array_equal(rings_from_scan_order(P), rings_true)
    np.testing.assert_array_equal(rings_from_elevation(P), rings_true)
    assert scan_edges(P, scan_ordered=True).max() == 0.0


def test_bad_inputs():
    with pytest.raises(InputError, match="rings"):
        edge_weights(np.zeros((3, 3)), np.zeros(2))
    with pytest.raises(InputError, match="points_lidar"):
        scan_edges(np.full((3, 3), np.nan))


def test_slope_compensation_keeps_steps_and_drops_planes():
    az = np.radians(np.arange(8) * 0.5)
    slope = ring_points(5.0 + 0.3 * np.arange(8), np.zeros(8), az)  # a wall seen at a grazing angle
    assert edge_weights(slope, np.zeros(8, int))[:-1].min() > 0.5
    np.testing.assert_allclose(edge_weights(slope, np.zeros(8, int), compensate_slope=True)[1:-1], 0.0, atol=1e-6)
    step = ring_points(np.array([5.0, 5.0, 5.0, 2.0, 2.0, 2.0]), np.zeros(6), az[:6])
    np.testing.assert_allclose(edge_weights(step, np.zeros(6, int), compensate_slope=True),
                               edge_weights(step, np.zeros(6, int)))


def test_edge_points_move_half_way_to_their_far_neighbour():
    az = np.radians(np.array([0.0, 0.5, 1.0, 1.5]))
    P = ring_points(np.array([2.0, 2.0, 6.0, 6.0]), np.zeros(4), az)
    X, moved = edge_boundary_points(P, np.zeros(4, int))
    np.testing.assert_allclose(X, edge_weights(P, np.zeros(4, int)))
    assert np.degrees(np.arctan2(moved[1, 1], moved[1, 0])) == pytest.approx(0.75)
    assert np.linalg.norm(moved[1]) == pytest.approx(2.0)
    np.testing.assert_allclose(moved[[0, 2, 3]], P[[0, 2, 3]], atol=1e-12)


def test_edges_of_a_moved_scan_are_found_along_the_rays_they_were_measured_on():
    # a ring swept while the sensor drives 0.4 m along +y: a near pole (2 m) in front of a far wall
    # (6 m); each point is then moved into the frame of the sweep's start (as a deskew does)
    az = np.radians(np.array([0.0, 0.5, 1.0, 1.5]))
    P_measured = ring_points(np.array([2.0, 2.0, 6.0, 6.0]), np.zeros(4), az)
    origins = np.stack([np.zeros(4), np.linspace(0.0, 0.4, 4), np.zeros(4)], axis=1)
    P_moved = P_measured + origins
    X, placed = edge_boundary_points(P_moved, np.zeros(4, int), origins=origins)
    X_raw, placed_raw = edge_boundary_points(P_measured, np.zeros(4, int))
    np.testing.assert_allclose(X, X_raw)
    # the edge lands where the scan saw it, carried by the same motion as its point
    np.testing.assert_allclose(placed[1], placed_raw[1] + origins[1], atol=1e-12)
    np.testing.assert_allclose(edge_weights(P_moved, np.zeros(4, int), origins=origins), X_raw)
    # from the moved frame's origin the far neighbour's parallax pulls the edge 0.25 deg off (9 mm at
    # 2 m), as far as the half step itself
    _, placed_parallax = edge_boundary_points(P_moved, np.zeros(4, int))
    assert np.linalg.norm(placed_parallax[1] - placed[1]) > 0.9 * np.linalg.norm(placed[1] - P_moved[1])
    with pytest.raises(InputError, match="origins"):
        edge_weights(P_moved, np.zeros(4, int), origins=np.zeros((3, 3)))


def test_paint_steps_on_the_road_are_edges_half_way_between_their_points():
    # one ring of a sensor 1.7 m above a flat road crosses a painted stripe (y from 1.0 to 1.15 m,
    # intensity 180 on asphalt of 20) ahead of it; a box 4 m away covers azimuths beyond 30 deg
    step = np.radians(0.2)
    az = np.arange(-np.pi / 3, np.pi / 3, step)
    ground = 1.7 / np.tan(np.radians(10.0))
    P = ring_points(np.full(len(az), ground / np.cos(np.radians(10.0))), np.full(len(az), np.radians(-10.0)), az)
    box = az > np.radians(30.0)
    P[box] *= 4.0 / np.linalg.norm(P[box], axis=1, keepdims=True)
    painted = (P[:, 1] >= 1.0) & (P[:, 1] <= 1.15) & ~box
    intensity = np.where(painted, 180.0, 20.0)
    intensity[box] = 180.0  # the box is as bright as the paint: its depth step is not a paint edge
    shuffled = np.random.default_rng(1).permutation(len(P))
    weights, points = intensity_edge_points(P[shuffled], np.zeros(len(P), int), intensity[shuffled])
    assert len(points) == 2
    np.testing.assert_allclose(weights, 160.0 / 180.0)
    half_step_m = ground * step / 2
    np.testing.assert_allclose(np.sort(points[:, 1]), [1.0, 1.15], atol=half_step_m)
    np.testing.assert_allclose(points[:, 2], P[0, 2], atol=1e-9)  # on the road
    weak, _ = intensity_edge_points(P, np.zeros(len(P), int), np.where(painted, 30.0, 20.0) + (box * 10.0),
                                    min_step=0.5)
    assert len(weak) == 0
    with pytest.raises(InputError, match="intensity"):
        intensity_edge_points(P, np.zeros(len(P), int), intensity[:-1])
