"""The campus's static geometry: a straight avenue along map x (``0 .. length_m``) with driving lanes
at y = +-1.75 m, parking strips with parked cars, raised sidewalks with trees, street lamps and
benches, lawns, and buildings on both sides whose facades have real depth (recessed windows
between piers and floor bands, doors, ground-floor pillars under a canopy, balconies, parapets).
Facade styles repeat along the avenue, so distant views look alike. The geometry depends only on
the world seed; the condition changes foliage (colour, crown density) and ground colours.

Map frame: x along the avenue, y to its left, z up, metres; the road surface is z = 0.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fusionloc.rng import as_generator
from fusionloc.sim.conditions import Condition
from fusionloc.sim.kernels import TEX_ASPHALT, TEX_GRASS, TEX_PAVING, TEX_PLASTER
from fusionloc.sim.scene import MeshBuilder, Part, rot_z

LANE_Y_M = 1.75           # centre of each driving lane
ROAD_HALF_M = 5.5         # driving lanes |y| < 3.5, parking strips 3.5 .. 5.5
SIDEWALK_OUT_M = 9.5
SIDEWALK_HEIGHT_M = 0.12
FACADE_Y_M = 12.0
FLOOR_HEIGHT_M = 3.2
BUILT_MARGIN_M = 25.0     # the avenue's paved ends reach 20 m beyond it


def campus_parts(world_seed: int, length_m: float, half_width_m: float, cond: Condition) -> list[Part]:
    """The static parts of the campus for ``world_seed`` under ``cond``, in ray-casting order."""
    L = float(length_m)
    return [_ground(L, cond), _road(L), _sidewalks(L), _buildings(as_generator(world_seed), L, half_width_m),
            _trees(as_generator([world_seed, 1]), L, cond), _street_furniture(as_generator([world_seed, 2]), L),
            _cars(as_generator([world_seed, 3]), L)]


def walker_mesh(mb: MeshBuilder, x: float, y: float, height: float, shirt: tuple[float, float, float]) -> None:
    legs = 0.47 * height
    mb.box((x - 0.12, y - 0.18, 0.0), (x + 0.12, y + 0.18, legs), (0.12, 0.12, 0.18), 0.15)
    mb.box((x - 0.14, y - 0.22, legs), (x + 0.14, y + 0.22, 0.86 * height), shirt, 0.3)
    mb.box((x - 0.1, y - 0.09, 0.87 * height), (x + 0.1, y + 0.09, height), (0.55, 0.4, 0.3), 0.3)


def _ground(L: float, cond: Condition) -> Part:
    mb = MeshBuilder()
    g, far = cond.grass_rgb, 200.0
    z = SIDEWALK_HEIGHT_M - 0.02
    for s in (-1, 1):  # lawns beside the sidewalks, out to the horizon
        y0, y1 = s * SIDEWALK_OUT_M, s * far
        mb.quad([(-far, y0, z), (L + far, y0, z), (L + far, y1, z), (-far, y1, z)], g, 0.35, TEX_GRASS)
    for x0, x1 in ((-far, -20.0), (L + 20.0, L + far)):  # beyond the road ends
        mb.quad([(x0, -SIDEWALK_OUT_M, 0.0), (x1, -SIDEWALK_OUT_M, 0.0), (x1, SIDEWALK_OUT_M, 0.0),
                 (x0, SIDEWALK_OUT_M, 0.0)], g, 0.35, TEX_GRASS)
    return mb.part("ground")


def _road(L: float) -> Part:
    mb = MeshBuilder()
    mb.quad([(-20.0, -ROAD_HALF_M, 0.0), (L + 20.0, -ROAD_HALF_M, 0.0), (L + 20.0, ROAD_HALF_M, 0.0),
             (-20.0, ROAD_HALF_M, 0.0)], (0.12, 0.12, 0.13), 0.12, TEX_ASPHALT)
    return mb.part("road")


def _sidewalks(L: float) -> Part:
    mb = MeshBuilder()
    for s in (-1, 1):
        y0, y1 = sorted((s * ROAD_HALF_M, s * SIDEWALK_OUT_M))
        mb.box((-20.0, y0, -0.05), (L + 20.0, y1, SIDEWALK_HEIGHT_M), (0.55, 0.53, 0.5), 0.4, TEX_PAVING)
    return mb.part("sidewalks")


FACADE_STYLES = (  # wall colour, window bay width, pier width, floors, balconies, colonnade
    ((0.72, 0.64, 0.52), 1.6, 0.8, 4, True, False),
    ((0.55, 0.25, 0.18), 1.4, 0.6, 3, False, True),
    ((0.8, 0.8, 0.78), 1.8, 0.7, 5, True, True),
)


def _buildings(rng: np.random.Generator, L: float, half_w: float) -> Part:
    mb = MeshBuilder()
    styles = rng.permutation(len(FACADE_STYLES))[:2]  # two styles alternate: views repeat
    for s in (-1, 1):
        x = -10.0 + rng.uniform(0, 4)
        k = 0
        while x < L + 10.0:
            length = float(rng.uniform(16.0, 22.0))
            style = FACADE_STYLES[styles[k % 2]]
            _building(mb, rng, s, x, x + length, min(half_w, FACADE_Y_M + 10.0), style)
            x += length + float(rng.uniform(3.0, 6.0))
            k += 1
    return mb.part("buildings")


def _building(mb: MeshBuilder, rng: np.random.Generator, s: int, x0: float, x1: float, y_back: float,
              style: tuple[Any, ...]) -> None:
    wall, bay, pier, floors, balconies, colonnade = style
    wall = np.clip(np.asarray(wall) * rng.uniform(0.9, 1.1), 0, 1)
    height = floors * FLOOR_HEIGHT_M
    recess = 0.3
    yf = s * FACADE_Y_M                      # outer facade plane (pier faces)
    yw = s * (FACADE_Y_M + recess)           # window plane, recessed
    y_lo, y_hi = sorted((yw, s * y_back))
    glass = (0.08, 0.1, 0.13)
    # body: its road-facing side is the glass plane seen through the window openings
    mb.box((x0, y_lo, 0.0), (x1, y_hi, height), wall, 0.5, TEX_PLASTER)
    front = np.array([[x0, yw, 0.0], [x1, yw, 0.0], [x1, yw, height], [x0, yw, height]])
    mb.quad(front - np.array([0.0, s * 0.005, 0.0]), glass, 0.05)
    fy_lo, fy_hi = sorted((yf, yw))
    n_bays = max(2, int((x1 - x0 - pier) // (bay + pier)))
    step = (x1 - x0 - pier) / n_bays
    for i in range(n_bays + 1):              # piers
        px = x0 + i * step
        mb.box((px, fy_lo, 0.0), (px + pier, fy_hi, height), wall, 0.5, TEX_PLASTER)
    for f in range(floors + 1):              # floor bands: sill + slab
        z0 = f * FLOOR_HEIGHT_M - (0.35 if f else 0.0)
        z1 = min(height + 0.5, f * FLOOR_HEIGHT_M + (0.9 if f < floors else 0.5))
        if f == 0:
            continue                          # ground floor bands are split around the door
        mb.box((x0, fy_lo, z0), (x1, fy_hi, z1), wall, 0.5, TEX_PLASTER)
    door = int(rng.integers(0, n_bays))
    for i in range(n_bays):
        bx0, bx1 = x0 + i * step + pier, x0 + (i + 1) * step
        if i == door:
            dy_lo, dy_hi = sorted((yw - s * 0.02, yw - s * 0.08))
            mb.box((bx0 + 0.1, dy_lo, 0.0), (bx1 - 0.1, dy_hi, 2.3), (0.3, 0.18, 0.1), 0.2)
        else:
            mb.box((bx0, fy_lo, 0.0), (bx1, fy_hi, 0.9), wall, 0.5, TEX_PLASTER)
    # parapet and cornice
    c_lo, c_hi = sorted((yf - s * 0.3, s * y_back))
    mb.box((x0 - 0.3, c_lo, height), (x1 + 0.3, c_hi, height + 0.6), wall * 0.8, 0.45)
    if colonnade:
        cy = yf - s * 1.8
        for i in range(n_bays + 1):
            mb.cylinder((x0 + i * step + pier / 2, cy, 0.0), 0.22, FLOOR_HEIGHT_M, wall * 0.95, 0.5)
        k_lo, k_hi = sorted((yf, yf - s * 2.2))
        mb.box((x0, k_lo, FLOOR_HEIGHT_M), (x1, k_hi, FLOOR_HEIGHT_M + 0.3), wall * 0.85, 0.45)
    if balconies:
        for f in range(1, floors):
            for i in range(n_bays):
                if rng.random() > 0.4:
                    continue
                bx0, bx1 = x0 + i * step + pier * 0.3, x0 + (i + 1) * step + pier * 0.7
                z = f * FLOOR_HEIGHT_M
                b_lo, b_hi = sorted((yf, yf - s * 1.1))
                mb.box((bx0, b_lo, z - 0.15), (bx1, b_hi, z), wall * 0.9, 0.5)
                r_lo, r_hi = sorted((yf - s * 1.05, yf - s * 1.1))
                mb.box((bx0, r_lo, z), (bx1, r_hi, z + 1.0), (0.25, 0.25, 0.27), 0.3)


def _trees(rng: np.random.Generator, L: float, cond: Condition) -> Part:
    mb = MeshBuilder()
    foliage = np.asarray(cond.foliage_rgb)
    for s in (-1, 1):
        x = rng.uniform(0, 6)
        while x < L:
            y = s * rng.uniform(8.3, 9.0)
            trunk_h = rng.uniform(2.2, 3.2)
            mb.cylinder((x, y, SIDEWALK_HEIGHT_M), rng.uniform(0.12, 0.2), trunk_h + 0.8, (0.25, 0.18, 0.12), 0.3)
            r = rng.uniform(1.4, 2.1) * cond.foliage_density
            crown_rng = as_generator([int(rng.integers(2**31)), 7])
            mb.blob((x, y, SIDEWALK_HEIGHT_M + trunk_h + r * 0.8), (r, r, r * 0.85), crown_rng, foliage, 0.25)
            x += rng.uniform(9.0, 13.0)
    return mb.part("trees")


def _street_furniture(rng: np.random.Generator, L: float) -> Part:
    mb = MeshBuilder()
    z0 = SIDEWALK_HEIGHT_M
    metal = (0.3, 0.32, 0.33)
    for s in (-1, 1):
        for x in np.arange(rng.uniform(2, 10), L, 25.0):   # street lamps with an arm over the road
            y = s * (ROAD_HALF_M + 0.4)
            mb.cylinder((x, y, z0), 0.08, 6.0, metal, 0.6)
            a_lo, a_hi = sorted((y, y - s * 1.5))
            mb.box((x - 0.05, a_lo, z0 + 5.9), (x + 0.05, a_hi, z0 + 6.05), metal, 0.6)
        for x in np.arange(rng.uniform(5, 20), L, 30.0):   # benches facing the road
            y = s * (SIDEWALK_OUT_M - 0.5)
            d_lo, d_hi = sorted((y - s * 0.25, y + s * 0.25))
            wood = (0.45, 0.3, 0.15)
            mb.box((x - 0.9, d_lo, z0 + 0.42), (x + 0.9, d_hi, z0 + 0.47), wood, 0.35)
            b_lo, b_hi = sorted((y + s * 0.2, y + s * 0.26))
            mb.box((x - 0.9, b_lo, z0 + 0.5), (x + 0.9, b_hi, z0 + 0.9), wood, 0.35)
            for lx in (-0.8, 0.8):
                mb.box((x + lx - 0.04, d_lo, z0), (x + lx + 0.04, d_hi, z0 + 0.42), metal, 0.5)
    return mb.part("furniture")


CAR_COLOURS = ((0.6, 0.05, 0.05), (0.05, 0.1, 0.4), (0.7, 0.7, 0.72), (0.05, 0.05, 0.05), (0.85, 0.85, 0.8),
               (0.2, 0.35, 0.2))


def _cars(rng: np.random.Generator, L: float) -> Part:
    mb = MeshBuilder()
    for s in (-1, 1):
        for x in np.arange(8.0, L - 8.0, 6.0):             # parking slots; the loop turns beyond them
            if rng.random() > 0.55:
                continue
            cx, cy = x + rng.uniform(-0.4, 0.4), s * rng.uniform(4.4, 4.6)
            paint = np.asarray(CAR_COLOURS[int(rng.integers(len(CAR_COLOURS)))])
            yaw = rng.uniform(-0.05, 0.05)
            mb.oriented_box((cx, cy, 0.7), (4.3, 1.8, 0.75), yaw, paint, 0.6)
            mb.oriented_box((cx - 0.3, cy, 1.35), (2.3, 1.6, 0.6), yaw, paint * 0.5 + 0.02, 0.1)
            for wx in (-1.4, 1.4):
                for wy in (-0.8, 0.8):
                    ox, oy, _ = rot_z(yaw) @ np.array([wx, wy, 0.0])
                    mb.oriented_box((cx + ox, cy + oy, 0.33), (0.65, 0.25, 0.65), yaw, (0.03, 0.03, 0.03), 0.05)
    return mb.part("cars")
