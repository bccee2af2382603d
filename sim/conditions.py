"""Recording conditions of the simulated campus: season, light and crowd.

``CONDITIONS`` / ``get_condition(name)``: ``train`` (summer noon), ``test1`` (autumn afternoon),
``test2`` (winter morning), and ``spring`` (spring morning): a season of its own for choosing
cross-season settings, so that neither test season is looked at while choosing. Colours are linear
RGB in 0..1; the sun direction is in the map frame (x along the avenue, y to its left, z up).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusionloc.config import config_to_dict
from fusionloc.errors import SimulationError


@dataclass(frozen=True)
class Condition:
    """Light, season and crowd of one recording condition (colours are linear RGB in 0..1)."""

    name: str
    sun_azimuth_rad: float      # from map +x towards +y
    sun_elevation_rad: float
    sun_rgb: tuple[float, float, float]
    sky_zenith_rgb: tuple[float, float, float]
    sky_horizon_rgb: tuple[float, float, float]
    ambient: float
    exposure: float
    foliage_rgb: tuple[float, float, float]
    foliage_density: float      # crown size factor, 0..1
    grass_rgb: tuple[float, float, float]
    pedestrians: int

    def sun_dir_map(self) -> NDArray[np.float64]:
        """Unit vector (3,) from the scene towards the sun, map frame."""
        ce = np.cos(self.sun_elevation_rad)
        return np.array([ce * np.cos(self.sun_azimuth_rad), ce * np.sin(self.sun_azimuth_rad),
                         np.sin(self.sun_elevation_rad)])

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)


CONDITIONS: dict[str, Condition] = {
    "train": Condition("train", np.radians(35.0), np.radians(58.0), (1.0, 0.97, 0.9),
                       (0.25, 0.45, 0.85), (0.7, 0.8, 0.92), 0.35, 1.0,
                       (0.16, 0.36, 0.08), 1.0, (0.22, 0.42, 0.12), 4),
    "test1": Condition("test1", np.radians(-60.0), np.radians(28.0), (1.0, 0.78, 0.55),
                       (0.35, 0.45, 0.7), (0.85, 0.75, 0.6), 0.3, 1.15,
                       (0.62, 0.3, 0.06), 0.75, (0.35, 0.33, 0.12), 8),
    "test2": Condition("test2", np.radians(150.0), np.radians(15.0), (0.9, 0.92, 1.0),
                       (0.5, 0.58, 0.72), (0.82, 0.84, 0.88), 0.5, 1.0,
                       (0.3, 0.25, 0.2), 0.35, (0.78, 0.8, 0.84), 6),
    "spring": Condition("spring", np.radians(-130.0), np.radians(38.0), (1.0, 0.92, 0.82),
                        (0.3, 0.5, 0.8), (0.78, 0.82, 0.86), 0.4, 0.9,
                        (0.38, 0.55, 0.16), 0.55, (0.3, 0.48, 0.16), 5),
}


def get_condition(name: str) -> Condition:
    """The named condition; :class:`SimulationError` names the valid ones otherwise."""
    try:
        return CONDITIONS[name]
    except KeyError:
        raise SimulationError(f"condition: expected one of {sorted(CONDITIONS)}, got {name!r}") from None
