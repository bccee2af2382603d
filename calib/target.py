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
