"""The simulated campus at one condition: static parts, pedestrians and an optional calibration board.

API:

- ``build_world(world_seed, condition, *, pedestrians=None, length_m=160, width_m=40) -> World``:
  the campus of :mod:`fusionloc.sim.campus`; the geometry depends only on ``world_seed``, the
  condition (:mod:`fusionloc.sim.conditions`) changes foliage, ground colours, light and pedestrians.
- ``World.scene_at(t_s) -> Scene``: the world at time ``t_s`` for ray casting (:mod:`fusionloc.sim.scene`):
  pedestrians walk along the sidewalks; the calibration board, if any, is placed by ``World.with_board``.
- ``World.sun_map(sun_dir) -> SunMap``: the static parts' sun map (:mod:`fusionloc.sim.sunmap`).

Map frame: x along the avenue, y to its left, z up, metres; the road surface is z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.target import TargetBoard
from fusionloc.calib.transforms import check_shape, transform_points
from fusionloc.errors import SimulationError
from fusionloc.rng import as_generator
from fusionloc.sim.campus import BUILT_MARGIN_M, FACADE_Y_M, campus_parts, walker_mesh
from fusionloc.sim.conditions import CONDITIONS, Condition, get_condition
from fusionloc.sim.scene import Layer, MeshBuilder, Part, Scene
from fusionloc.sim.sunmap import SunMap, build_sun_map

SUN_MAPS_KEPT = 2


@dataclass(frozen=True)
class Walker:
    """A pedestrian walking along a sidewalk at constant speed, wrapping around the avenue ends."""

    x0_m: float
    y_m: float
    speed_mps: float
    height_m: float
    shirt_rgb: tuple[float, float, float]

    def x_at(self, t_s: float, length_m: float) -> float:
        return float((self.x0_m + self.speed_mps * t_s) % length_m)


@dataclass(frozen=True)
class World:
    """Static parts, walkers and an optional calibration board; see the module docstring."""

    world_seed: int
    condition: Condition
    length_m: float
    width_m: float
    parts: tuple[Part, ...]
    walkers: tuple[Walker, ...] = ()
    board: TargetBoard | None = None
    T_map_board: NDArray[np.float64] | None = None
    _cache: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)
    _static: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)  # kept by with_board

    @property
    def triangle_count(self) -> int:
        return sum(len(p.triangles) for p in self.parts)

    def with_board(self, board: TargetBoard, T_map_board: NDArray[np.float64]) -> World:
        """This world with ``board`` placed at ``T_map_board`` (board frame: see calib.target)."""
        T = check_shape(T_map_board, (4, 4), "T_map_board")
        return replace(self, board=board, T_map_board=T.copy(), _cache={})

    def dynamic_parts(self, t_s: float) -> list[Part]:
        """One part per pedestrian at time ``t_s``, and the board if any."""
        parts = []
        for i, w in enumerate(self.walkers):
            mb = MeshBuilder()
            walker_mesh(mb, w.x_at(t_s, self.length_m), w.y_m, w.height_m, w.shirt_rgb)
            parts.append(mb.part(f"pedestrian {i}"))
        if self.board is not None and self.T_map_board is not None:
            parts.append(board_part(self.board, self.T_map_board))
        return parts

    def sun_map(self, sun_dir: NDArray[np.float64]) -> SunMap:
        """The sun map of the static parts for unit ``sun_dir`` (3,) over the built area (the avenue, its
        ends and the buildings); cached per world and direction."""
        key = "sun " + np.asarray(sun_dir, dtype=np.float64).tobytes().hex()
        if key not in self._static:
            vertices = np.concatenate([p.vertices for p in self.parts])
            lo = np.maximum(vertices.min(axis=0), [-BUILT_MARGIN_M, -self.width_m / 2, -np.inf])
            hi = np.minimum(vertices.max(axis=0), [self.length_m + BUILT_MARGIN_M, self.width_m / 2, np.inf])
            kept = [k for k in self._static if k.startswith("sun ")]
            if len(kept) >= SUN_MAPS_KEPT:
                del self._static[kept[0]]
            self._static[key] = build_sun_map(list(self.parts), sun_dir, lo, hi)
        return self._static[key]

    def scene_at(self, t_s: float = 0.0) -> Scene:
        """The scene at time ``t_s`` (seconds from the start of the recording); cached per time, the static
        layer once per world."""
        key = 0.0 if not self.walkers else float(t_s)
        if self._cache.get("t") != key:
            if "layer" not in self._static:
                self._static["layer"] = Layer(list(self.parts))
            self._cache["scene"] = Scene(list(self.parts), self.dynamic_parts(key), self._static["layer"])
            self._cache["t"] = key
        return self._cache["scene"]


def board_part(board: TargetBoard, T_map_board: NDArray[np.float64], thickness_m: float = 0.01) -> Part:
    """The board as a thin plate with four real circular holes, placed at ``T_map_board``.

    Each quadrant of the board is a rectangle around one hole centre; the annulus between the hole
    circle and the rectangle outline is split into quads along rays from the hole centre (the
    rectangle corners are among the ray angles, so every outer edge is straight).
    """
    w2, h2 = board.width_m / 2, board.height_m / 2
    front_v: list[NDArray[np.float64]] = []
    front_t: list[NDArray[np.int64]] = []
    for cx, cy, _ in board.hole_centers_board():
        x0, x1 = (-w2, 0.0) if cx < 0 else (0.0, w2)
        y0, y1 = (-h2, 0.0) if cy < 0 else (0.0, h2)
        corners = np.arctan2(np.array([y0, y0, y1, y1]) - cy, np.array([x0, x1, x1, x0]) - cx)
        ang = np.unique(np.concatenate([np.linspace(-np.pi, np.pi, 49)[:-1], corners]) % (2 * np.pi))
        d = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        with np.errstate(divide="ignore"):
            tx = np.where(d[:, 0] > 0, (x1 - cx) / d[:, 0], np.where(d[:, 0] < 0, (x0 - cx) / d[:, 0], np.inf))
            ty = np.where(d[:, 1] > 0, (y1 - cy) / d[:, 1], np.where(d[:, 1] < 0, (y0 - cy) / d[:, 1], np.inf))
        inner = np.array([cx, cy]) + board.hole_radius_m * d
        outer = np.array([cx, cy]) + np.minimum(tx, ty)[:, None] * d
        n = len(ang)
        base = sum(len(v) for v in front_v)
        front_v.append(np.concatenate([inner, outer]))
        i = np.arange(n)
        j = (i + 1) % n
        front_t.append(base + np.concatenate([np.stack([i, j, n + j], 1), np.stack([i, n + j, n + i], 1)]))
    xy = np.concatenate(front_v)
    tris = np.concatenate(front_t)
    mb = MeshBuilder()
    for z in (0.0, thickness_m):  # front (facing the rig) and back faces
        mb.add(np.column_stack([xy, np.full(len(xy), z)]), tris, (0.8, 0.8, 0.78), 0.7)
    vertices = transform_points(T_map_board, np.concatenate(mb.vertices))
    mb.vertices = [vertices]
    return mb.part("board")


def _rgb(values: NDArray[np.float64]) -> tuple[float, float, float]:
    r, g, b = (float(v) for v in values)
    return r, g, b


def build_world(world_seed: int, condition: Condition | str, *, pedestrians: int | None = None,
                length_m: float = 160.0, width_m: float = 40.0) -> World:
    """The procedural campus for ``world_seed`` under ``condition`` (name or :class:`Condition`)."""
    cond = get_condition(condition) if isinstance(condition, str) else condition
    if not (np.isfinite(length_m) and 40.0 <= length_m <= 2000.0):
        raise SimulationError(f"world length_m: expected 40 .. 2000 m, got {length_m}")
    if not (np.isfinite(width_m) and 2 * (FACADE_Y_M + 4.0) <= width_m <= 200.0):
        raise SimulationError(f"world width_m: expected {2 * (FACADE_Y_M + 4.0):.0f} .. 200 m, got {width_m}")
    n_walkers = cond.pedestrians if pedestrians is None else int(pedestrians)
    if n_walkers < 0:
        raise SimulationError(f"pedestrians: expected a count >= 0, got {n_walkers}")
    L, half_w = float(length_m), float(width_m) / 2
    parts = campus_parts(world_seed, L, half_w, cond)
    walker_rng = as_generator([world_seed, 4, list(CONDITIONS).index(cond.name) if cond.name in CONDITIONS else 9])
    walkers = tuple(
        Walker(float(walker_rng.uniform(0, L)), float(walker_rng.choice([-1, 1]) * walker_rng.uniform(6.2, 8.8)),
               float(walker_rng.choice([-1, 1]) * walker_rng.uniform(1.0, 1.6)), float(walker_rng.uniform(1.55, 1.9)),
               _rgb(walker_rng.uniform(0.05, 0.8, 3)))
        for _ in range(n_walkers))
    return World(int(world_seed), cond, L, float(width_m), tuple(parts), walkers)
