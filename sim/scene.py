"""Triangle geometry of the simulated world and its ray casting.

- ``MeshBuilder`` collects triangles with per-triangle albedo (linear RGB), LiDAR reflectivity and
  texture kind; ``MeshBuilder.part(name)`` freezes them into a :class:`Part`.
- ``Scene``: a static Open3D ``RaycastingScene`` layer built once per world and a small layer of the
  dynamic objects (pedestrians, the board). ``Scene.cast(rays)`` returns hit distance, flat triangle
  index and unit normals facing the ray; ``Scene.albedo_at`` / ``Scene.reflectivity_at`` apply the
  procedural textures (grass, asphalt with lane markings, paving, plaster).

Map frame: x along the avenue, y to its left, z up, metres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from fusionloc.errors import SimulationError
from fusionloc.sim.kernels import TEX_PLAIN, finish_hits, noise_tables, rays_into_boxes, reflectivities, textured_albedo

F32 = NDArray[np.float32]

PAINT_REFLECTIVITY = 1.5  # > 1: retro-reflective

_BOX = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0)
_BOX_V = np.asarray(_BOX.vertices) - 0.5
_BOX_T = np.asarray(_BOX.triangles)
_CYL = o3d.geometry.TriangleMesh.create_cylinder(radius=1.0, height=1.0, resolution=8, split=1)
_CYL_V = np.asarray(_CYL.vertices)
_CYL_T = np.asarray(_CYL.triangles)
_BLOB = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_midpoint(1)
_BLOB_V = np.asarray(_BLOB.vertices) / np.linalg.norm(np.asarray(_BLOB.vertices), axis=1, keepdims=True)
_BLOB_T = np.asarray(_BLOB.triangles)


def rot_z(yaw: float) -> NDArray[np.float64]:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class MeshBuilder:
    """Collects triangles with per-triangle albedo, LiDAR reflectivity and texture kind."""

    vertices: list[NDArray[np.float64]] = field(default_factory=list)
    triangles: list[NDArray[np.int64]] = field(default_factory=list)
    albedo: list[NDArray[np.float64]] = field(default_factory=list)
    reflectivity: list[NDArray[np.float64]] = field(default_factory=list)
    texture: list[NDArray[np.uint8]] = field(default_factory=list)
    _count: int = 0

    def add(self, vertices: NDArray[np.float64], triangles: NDArray[np.int64], albedo: Any,
            reflectivity: float, texture: int = TEX_PLAIN) -> None:
        n = len(triangles)
        self.vertices.append(np.asarray(vertices, dtype=np.float64))
        self.triangles.append(np.asarray(triangles, dtype=np.int64) + self._count)
        self._count += len(vertices)
        self.albedo.append(np.broadcast_to(np.asarray(albedo, dtype=np.float64), (n, 3)))
        self.reflectivity.append(np.full(n, reflectivity))
        self.texture.append(np.full(n, texture, dtype=np.uint8))

    def box(self, lo: Any, hi: Any, albedo: Any, reflectivity: float, texture: int = TEX_PLAIN) -> None:
        """Axis-aligned box between corners ``lo`` and ``hi`` (map frame)."""
        lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        self.add((_BOX_V + 0.5) * (hi - lo) + lo, _BOX_T, albedo, reflectivity, texture)

    def oriented_box(self, center: Any, size: Any, yaw: float, albedo: Any, reflectivity: float) -> None:
        v = _BOX_V * np.asarray(size) @ rot_z(yaw).T + np.asarray(center)
        self.add(v, _BOX_T, albedo, reflectivity)

    def cylinder(self, base: Any, radius: float, height: float, albedo: Any, reflectivity: float) -> None:
        """Vertical 8-sided cylinder standing on ``base`` (x, y, z)."""
        v = _CYL_V * np.array([radius, radius, height]) + np.asarray(base) + np.array([0.0, 0.0, height / 2])
        self.add(v, _CYL_T, albedo, reflectivity)

    def blob(self, center: Any, radii: Any, rng: np.random.Generator, albedo: NDArray[np.float64],
             reflectivity: float) -> None:
        """Irregular ellipsoid (80 triangles) with per-triangle colour variation, e.g. a tree crown."""
        bumps = rng.uniform(0.8, 1.15, size=(len(_BLOB_V), 1))
        v = _BLOB_V * bumps * np.asarray(radii) + np.asarray(center)
        shade = rng.uniform(0.75, 1.2, size=(len(_BLOB_T), 1))
        self.add(v, _BLOB_T, np.clip(albedo * shade, 0, 1), reflectivity)

    def quad(self, corners: Any, albedo: Any, reflectivity: float, texture: int = TEX_PLAIN) -> None:
        """Planar quad from 4 corners in order."""
        self.add(np.asarray(corners, dtype=np.float64), np.array([[0, 1, 2], [0, 2, 3]]), albedo,
                 reflectivity, texture)

    def part(self, name: str) -> Part:
        if not self.triangles:
            raise SimulationError(f"world part {name!r} has no triangles")
        return Part(name, np.concatenate(self.vertices).astype(np.float32),
                    np.concatenate(self.triangles).astype(np.uint32),
                    np.concatenate(self.albedo).astype(np.float32),
                    np.concatenate(self.reflectivity).astype(np.float32),
                    np.concatenate(self.texture))


@dataclass(frozen=True)
class Part:
    """One geometry of the scene: vertices (V,3), triangles (T,3) and per-triangle materials."""

    name: str
    vertices: F32
    triangles: NDArray[np.uint32]
    albedo: F32          # (T,3) linear RGB
    reflectivity: F32    # (T,) LiDAR reflectivity 0..1 (diffuse), > 1 retro-reflective
    texture: NDArray[np.uint8]


@dataclass(frozen=True)
class Hits:
    """Result of :meth:`Scene.cast` for N rays: ``t`` (N,) distance in ray-direction units (inf =
    miss), ``tri`` (N,) flat triangle index (-1 = miss), ``normal`` (N,3) unit normals facing the ray."""

    t: F32
    tri: NDArray[np.int64]
    normal: F32

    @property
    def hit(self) -> NDArray[np.bool_]:
        return self.tri >= 0


class Layer:
    """One committed ``RaycastingScene`` over parts whose triangles are numbered from ``first_triangle``
    on, with the bounding box (P,3)..(P,3) of each part."""

    def __init__(self, parts: list[Part], first_triangle: int = 0) -> None:
        self.raycaster = o3d.t.geometry.RaycastingScene()
        offsets = [first_triangle]
        for p in parts:
            gid = self.raycaster.add_triangles(o3d.core.Tensor.from_numpy(p.vertices),
                                                  o3d.core.Tensor.from_numpy(p.triangles))
            if gid != len(offsets) - 1:
                raise SimulationError(f"unexpected geometry id {gid} for part {p.name!r}")
            offsets.append(offsets[-1] + len(p.triangles))
        self.offsets = np.asarray(offsets[:-1], dtype=np.int64)   # flat index of each geometry's first triangle
        self.end = int(offsets[-1])
        self.lo = np.array([p.vertices.min(axis=0) for p in parts], dtype=np.float32).reshape(-1, 3) - BOX_MARGIN_M
        self.hi = np.array([p.vertices.max(axis=0) for p in parts], dtype=np.float32).reshape(-1, 3) + BOX_MARGIN_M

    def cast(self, rays: F32) -> Hits:
        out = self.raycaster.cast_rays(o3d.core.Tensor.from_numpy(rays))
        normal = out["primitive_normals"].numpy()
        tri = finish_hits(rays, out["geometry_ids"].numpy(), out["primitive_ids"].numpy(), normal, self.offsets,
                          o3d.t.geometry.RaycastingScene.INVALID_ID)
        return Hits(out["t_hit"].numpy(), tri, normal)

    def occluded(self, rays: F32, tnear: float) -> NDArray[np.bool_]:
        return self.raycaster.test_occlusions(o3d.core.Tensor.from_numpy(rays), tnear=tnear).numpy().astype(bool)


BOX_MARGIN_M = 0.01


class Scene:
    """The static world's ray-casting layer (built once per world) and a small layer of the dynamic
    objects at one time (pedestrians, the board), with the material tables of all their triangles.

    Only rays that enter a dynamic object's bounding box before their static hit are cast against the
    dynamic layer, so moving objects cost neither a rebuild of the static structure nor a second full cast.
    """

    def __init__(self, static_parts: list[Part], dynamic_parts: Sequence[Part] = (), static: Layer | None = None
                 ) -> None:
        if not static_parts:
            raise SimulationError("scene: no geometry")
        self.static = Layer(list(static_parts)) if static is None else static
        self.dynamic = Layer(list(dynamic_parts), self.static.end) if dynamic_parts else None
        self.raycaster = self.static.raycaster
        parts = list(static_parts) + list(dynamic_parts)
        self.albedo = np.concatenate([p.albedo for p in parts])
        self.reflectivity = np.concatenate([p.reflectivity for p in parts])
        self.texture = np.concatenate([p.texture for p in parts])
        self.part_names = [p.name for p in parts]
        self.triangle_count = len(self.texture)

    def cast(self, rays: F32, dynamic_candidates: NDArray[np.int64] | None = None) -> Hits:
        """First hits of rays (N,6) float32 ``[ox oy oz dx dy dz]``. ``dynamic_candidates``: indices of a
        superset of the rays that enter a dynamic object's box (all rays when None)."""
        rays = np.ascontiguousarray(rays, dtype=np.float32)
        hits = self.static.cast(rays)
        if self.dynamic is not None:
            if dynamic_candidates is None:
                near = np.flatnonzero(rays_into_boxes(rays, hits.t, self.dynamic.lo, self.dynamic.hi))
            else:
                subset = np.ascontiguousarray(rays[dynamic_candidates])
                near = dynamic_candidates[rays_into_boxes(subset, hits.t[dynamic_candidates], self.dynamic.lo,
                                                          self.dynamic.hi)]
            if len(near):
                dyn = self.dynamic.cast(np.ascontiguousarray(rays[near]))
                closer = dyn.t < hits.t[near]
                sel = near[closer]
                hits.t[sel], hits.tri[sel], hits.normal[sel] = dyn.t[closer], dyn.tri[closer], dyn.normal[closer]
        return hits

    def occluded(self, rays: F32, tnear: float = 0.0) -> NDArray[np.bool_]:
        """True where rays (N,6) float32 hit anything beyond ``tnear``."""
        if len(rays) == 0:
            return np.zeros(0, dtype=bool)
        rays = np.ascontiguousarray(rays, dtype=np.float32)
        occluded = self.static.occluded(rays, tnear)
        if self.dynamic is not None:
            t_max = np.where(occluded, np.float32(-1.0), np.float32(np.inf))   # occluded already: skip
            near = np.flatnonzero(rays_into_boxes(rays, t_max, self.dynamic.lo, self.dynamic.hi))
            if len(near):
                occluded[near] = self.dynamic.occluded(np.ascontiguousarray(rays[near]), tnear)
        return occluded

    def albedo_at(self, tri: NDArray[np.int64], points_world: F32) -> F32:
        """Textured albedo (N,3), linear RGB, at hit points (N,3) on triangles ``tri`` (N,) (grass, asphalt
        with lane paint, paving slabs with joints, plaster: value noise on fixed lattices)."""
        return textured_albedo(np.ascontiguousarray(tri), np.ascontiguousarray(points_world, dtype=np.float32),
                               self.albedo, self.texture, NOISE_TABLES)

    def reflectivity_at(self, tri: NDArray[np.int64], points_world: F32) -> F32:
        """LiDAR reflectivity (N,) at hit points (N,3) on triangles ``tri`` (N,); lane paint is retro-reflective."""
        return reflectivities(np.ascontiguousarray(tri), np.ascontiguousarray(points_world, dtype=np.float32),
                              self.reflectivity, self.texture, PAINT_REFLECTIVITY)


NOISE_TABLES = noise_tables()


def box_corners(lo: NDArray[Any], hi: NDArray[Any]) -> NDArray[np.float64]:
    """The 8 corners (B,8,3) of axis-aligned boxes between ``lo`` (B,3) and ``hi`` (B,3)."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    return np.stack([np.where(np.array([i & 1, i & 2, i & 4], dtype=bool), hi, lo) for i in range(8)], axis=1)
