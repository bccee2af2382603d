"""Geometry of a Velas-style calibration board: a plane with four circular holes in a 2x2 grid.

Board frame: origin at the board centre, x to the board's right, y down, z the normal pointing
away from the sensors' side (so the board faces the rig along -z). Metres.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from fusionloc.config import config_from_dict, config_to_dict
from fusionloc.errors import InputError


@dataclass(frozen=True)
class TargetBoard:
    """Board of ``width_m`` x ``height_m`` with four holes of ``hole_radius_m``.

    Hole centres sit at (±spacing_x/2, ±spacing_y/2) from the board centre.
    """

    width_m: float = 1.5
    height_m: float = 1.3
    hole_radius_m: float = 0.22
    hole_spacing_x_m: float = 0.7
    hole_spacing_y_m: float = 0.6

    def __post_init__(self) -> None:
        for key, value in asdict(self).items():
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise InputError(f"target {key}: expected a positive number of metres, got {value!r}")
        r = self.hole_radius_m
        if self.hole_spacing_x_m <= 2 * r or self.hole_spacing_y_m <= 2 * r:
            raise InputError("target: holes overlap (spacing must exceed twice the hole radius)")
        if self.hole_spacing_x_m / 2 + r >= self.width_m / 2 or self.hole_spacing_y_m / 2 + r >= self.height_m / 2:
            raise InputError("target: holes reach the board edge (board too small for spacing + radius)")

    def hole_centers_board(self) -> NDArray[np.float64]:
        """Hole centres (4,3) in the board frame, order: top-left, top-right, bottom-left, bottom-right."""
        hx, hy = self.hole_spacing_x_m / 2, self.hole_spacing_y_m / 2
        return np.array([[-hx, -hy, 0.0], [hx, -hy, 0.0], [-hx, hy, 0.0], [hx, hy, 0.0]])

    def contains_board_xy(self, xy_board: NDArray[np.float64]) -> NDArray[np.bool_]:
        """True for board-plane points (N,2) on the board material (inside the outline, outside holes)."""
        xy = np.asarray(xy_board, dtype=np.float64)
        inside = (np.abs(xy[:, 0]) <= self.width_m / 2) & (np.abs(xy[:, 1]) <= self.height_m / 2)
        centres = self.hole_centers_board()[:, :2]
        d2 = ((xy[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2)
        in_hole = (d2 < self.hole_radius_m**2).any(axis=1)
        return inside & ~in_hole

    def boundary_points_board(self, spacing_m: float) -> NDArray[np.float64]:
        """Points (N,3) every ``spacing_m`` along the outline and the four hole rims, board frame (z = 0)."""
        if not spacing_m > 0:
            raise InputError(f"boundary spacing: expected > 0 m, got {spacing_m}")
        w, h, r = self.width_m / 2, self.height_m / 2, self.hole_radius_m
        xs, ys = np.arange(-w, w, spacing_m), np.arange(-h, h, spacing_m)
        sides = [np.column_stack([xs, np.full_like(xs, y)]) for y in (-h, h)]
        sides += [np.column_stack([np.full_like(ys, x), ys]) for x in (-w, w)]
        angles = np.arange(0.0, 2 * np.pi, spacing_m / r)
        rims = [c + r * np.column_stack([np.cos(angles), np.sin(angles)]) for c in self.hole_centers_board()[:, :2]]
        xy = np.concatenate(sides + rims)
        return np.column_stack([xy, np.zeros(len(xy))])

    def near_board(self, points_board: NDArray[np.float64], margin_m: float) -> NDArray[np.bool_]:
        """True for points (N,3), board frame, within ``margin_m`` of the board's plane and outline."""
        P = np.asarray(points_board, dtype=np.float64)
        return ((np.abs(P[:, 2]) < margin_m) & (np.abs(P[:, 0]) < self.width_m / 2 + margin_m)
                & (np.abs(P[:, 1]) < self.height_m / 2 + margin_m))

    def to_dict(self) -> dict[str, float]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: object, source: str = "target") -> TargetBoard:
        try:
            return config_from_dict(cls, data, source, InputError)
        except InputError as err:
            raise InputError(f"{source}: {err}") from err


# Default board: 0.44 m holes span >= 3 VLP-16 rings (2 deg apart) out to 4 m (4 m * tan 2 deg = 0.14 m).
DEFAULT_TARGET = TargetBoard()
