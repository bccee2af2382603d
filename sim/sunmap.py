"""The sun map: the static triangles' exact height map seen from the sun, built once per world and sun
direction, from which the camera takes the cast shadows it can decide (see ``kernels.sun_map_raster``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusionloc.errors import SimulationError
from fusionloc.sim.kernels import sun_map_raster
from fusionloc.sim.scene import F32, Part, box_corners

SUN_TEXEL_M = 0.05
SUN_MAP_MAX_TEXELS = 6_000_000   # coarser texels for long worlds


@dataclass(frozen=True)
class SunMap:
    """Exact sun-space height map of static triangles (see ``kernels.sun_map_raster``): rows of
    ``basis`` (3,3) are the sun plane axes a, b and the unit vector towards the sun; texel (r, c) spans
    a in a0 + c * texel_m, b in b0 + r * texel_m. ``plane`` is indexed by flat triangle index."""

    basis: NDArray[np.float64]
    a0: float
    b0: float
    texel_m: float
    texels: F32                   # (nb,na,2): bound and triangle code of each texel (see pack_texels)
    plane: NDArray[np.float64]

    def boxes(self, lo: F32, hi: F32) -> NDArray[np.float64]:
        """Sun-space extent (B,5) ``[a_lo a_hi b_lo b_hi h_hi]`` of axis-aligned map boxes (B,3)..(B,3)."""
        sun_space = box_corners(lo, hi) @ self.basis.T                             # (B,8,3)
        return np.column_stack([sun_space[..., 0].min(1), sun_space[..., 0].max(1), sun_space[..., 1].min(1),
                                sun_space[..., 1].max(1), sun_space[..., 2].max(1)]).reshape(-1, 5)


def sun_basis(sun_dir: NDArray[np.float64]) -> NDArray[np.float64]:
    """Orthonormal rows (3,3): two axes of the plane across the sun direction, the first along the avenue
    (map x) as seen from the sun so that the map of the long built strip has few empty texels, then
    the sun direction."""
    s = np.asarray(sun_dir, dtype=np.float64) / np.linalg.norm(sun_dir)
    axis = np.array([1.0, 0.0, 0.0]) if abs(s[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = axis - (axis @ s) * s
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(s, e1), s])


MAX_PACKED_TRIANGLE = 1 << 24   # triangle indices below this are exact in float32


def pack_texels(top: NDArray[np.int32], bound: F32, below: NDArray[np.int32]) -> F32:
    """``bound`` (nb,na) and a triangle code side by side in one (nb,na,2) float32 array, so that a
    lookup reads one cache line: ``top`` where a triangle covers the texel, else ``-below - 2`` where
    a plane bounds it from above, else -1."""
    if top.size and int(max(top.max(), below.max())) >= MAX_PACKED_TRIANGLE:
        raise SimulationError(f"sun map: more than {MAX_PACKED_TRIANGLE} triangles")
    code = np.where(top >= 0, top, np.where(below >= 0, -below - 2, -1))
    return np.stack([bound.astype(np.float32), code.astype(np.float32)], axis=-1)


def build_sun_map(parts: list[Part], sun_dir: NDArray[np.float64], region_lo: NDArray[np.float64],
                  region_hi: NDArray[np.float64]) -> SunMap:
    """The sun map of ``parts`` over the sun-space shadow of the map box ``region_lo``..``region_hi`` (3,)."""
    basis = sun_basis(sun_dir)
    ab = box_corners(region_lo[None], region_hi[None])[0] @ basis[:2].T
    lo, hi = ab.min(axis=0), ab.max(axis=0)
    texel = max(SUN_TEXEL_M, float(np.sqrt(np.prod(hi - lo) / SUN_MAP_MAX_TEXELS)))
    na, nb = (int(np.ceil(e)) for e in (hi - lo) / texel)
    first = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    triangles = np.concatenate([p.triangles.astype(np.int64) + f for p, f in zip(parts, first, strict=True)])
    vertices = np.concatenate([p.vertices for p in parts]).astype(np.float64) @ basis.T
    top, bound, below, plane = sun_map_raster(np.ascontiguousarray(vertices[:, :2]),
                                              np.ascontiguousarray(vertices[:, 2]), triangles, float(lo[0]),
                                              float(lo[1]), texel, na, nb)
    return SunMap(basis, float(lo[0]), float(lo[1]), texel, pack_texels(top, bound, below), plane)
