"""The board's outline as the fine stage's edge points in target mode: the model's boundary points,
the replacement of the board's own ring edges, and a simulated sweep recovered with them."""

from __future__ import annotations

import numpy as np
import pytest

from fusionloc.calib.pipeline import BOARD_MARGIN_M, CalibConfig, calibrate, with_board_outline
from fusionloc.calib.target import DEFAULT_TARGET, TargetBoard
from fusionloc.calib.transforms import from_rotvec, to_rotvec, transform_points
from fusionloc.errors import InputError


def distance_to_boundary(board: TargetBoard, xy: np.ndarray) -> np.ndarray:
    """Distance (N,) of board-plane points to the nearest side of the outline or hole rim."""
    w, h = board.width_m / 2, board.height_m / 2
    sides = np.minimum(np.abs(np.abs(xy[:, 0]) - w) + np.maximum(np.abs(xy[:, 1]) - h, 0.0),
                       np.abs(np.abs(xy[:, 1]) - h) + np.maximum(np.abs(xy[:, 0]) - w, 0.0))
    centres = board.hole_centers_board()[:, :2]
    rims = np.abs(np.linalg.norm(xy[:, None] - centres[None], axis=2) - board.hole_radius_m).min(axis=1)
    return np.minimum(sides, rims)


@pytest.mark.parametrize("board", [DEFAULT_TARGET, TargetBoard(1.0, 0.8, 0.12, 0.5, 0.4)])
def test_boundary_points_trace_the_outline_and_the_rims(board: TargetBoard) -> None:
    spacing = 0.01
    points = board.boundary_points_board(spacing)
    assert np.all(points[:, 2] == 0.0)
    assert distance_to_boundary(board, points[:, :2]).max() < 1e-9
    length = 2 * (board.width_m + board.height_m) + 4 * 2 * np.pi * board.hole_radius_m
    assert abs(len(points) - length / spacing) <= 12  # one point more or less per side and rim
    with pytest.raises(InputError, match="spacing"):
        board.boundary_points_board(0.0)


def test_the_boards_ring_edges_give_way_to_its_outline() -> None:
    rng = np.random.default_rng(5)
    T_lidar_board = from_rotvec(rng.normal(0.0, 0.3, 3), [3.0, 0.4, -0.2])
    board = DEFAULT_TARGET
    on_board = np.column_stack([rng.uniform(-0.7, 0.7, 50), rng.uniform(-0.6, 0.6, 50), rng.normal(0, 0.02, 50)])
    scene = np.column_stack([rng.uniform(-3, 3, 40), rng.uniform(-3, 3, 40), rng.uniform(0.5, 4, 40)])
    points_board = np.concatenate([on_board, scene])
    points_lidar = transform_points(T_lidar_board, points_board)
    weights = rng.uniform(0.5, 2.0, len(points_lidar))
    config = CalibConfig(board_model_weight=2.5, board_model_spacing_m=0.02)
    out_points, out_weights = with_board_outline(points_lidar, weights, T_lidar_board, config)
    kept = ~board.near_board(points_board, BOARD_MARGIN_M)
    assert kept[:50].sum() == 0 and kept[50:].sum() > 30  # the scene's points beyond the margin stay
    n_scene = int(kept.sum())
    np.testing.assert_allclose(out_points[:n_scene], points_lidar[kept])
    np.testing.assert_allclose(out_weights[:n_scene], weights[kept])
    outline = board.boundary_points_board(0.02)
    np.testing.assert_allclose(out_points[n_scene:], transform_points(T_lidar_board, outline))
    assert np.all(out_weights[n_scene:] == 2.5)
    with pytest.raises(InputError, match="board_model_weight"):
        CalibConfig(board_model_weight=0.0)


def test_a_sweep_calibrated_on_the_outline_is_accurate_and_says_so(sweep) -> None:
    """Random rig (extrinsic seed 3) -> rendered sweep -> target calibration -> the truth, each
    axis within 3 sigma and none of them reported as poorly observed."""
    run = calibrate(sweep.recording, CalibConfig(board_model_edges=True), progress=False)
    assert all(v.T_lidar_board is not None for v in run.views)
    rotvec, t = to_rotvec(sweep.T_cam_lidar @ np.linalg.inv(run.T_cam_lidar))
    error = np.concatenate([np.degrees(rotvec), t * 100])
    assert np.linalg.norm(error[:3]) < 0.1 and np.linalg.norm(error[3:]) < 1.0
    sigma = np.array(list(run.fine.uncertainty.values()))
    assert np.all(np.abs(error) <= 3 * sigma)
    assert run.poorly_observed == []
