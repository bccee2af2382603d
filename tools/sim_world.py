"""Procedural campus for the rig simulator: geometry, materials and lighting conditions.

API:

- ``build_world(world_seed, condition, *, pedestrians=None, length_m=160, width_m=40) -> World``:
  a straight avenue along map x (``0 .. length_m``) with driving lanes at y = +-1.75 m, parking
  strips with parked cars, raised sidewalks with trees, street lamps and benches, lawns, and
  buildings on both sides whose facades have real depth (recessed windows between piers and floor
  bands, doors, ground-floor pillars under a canopy, balconies, parapets). Facade styles repeat
  along the avenue, so distant views look alike. The geometry depends only on ``world_seed``; the
  condition changes foliage (colour, crown density), ground colours, light and pedestrians.
- ``World.scene_at(t_s) -> Scene``: the world at time ``t_s`` for Open3D's ``RaycastingScene``: a
  static layer built once per world and a small layer of the dynamic objects (pedestrians walk along
  the sidewalks; the calibration board, if any, is placed by ``World.with_board``).
  ``Scene.cast(rays)`` returns hit distance, flat triangle index and unit normals facing the ray;
  ``Scene.albedo_at(tri, points_world)`` (linear RGB) and
  ``Scene.reflectivity_at(tri, points_world)`` (LiDAR) apply the procedural textures (grass,
  asphalt with lane markings, paving, plaster).
- ``World.sun_map(sun_dir) -> SunMap``: the static parts' exact height map seen from the sun, built
  once per world and sun direction, from which the camera takes the cast shadows it can decide.
- ``CONDITIONS`` / ``get_condition(name)``: ``train`` (summer noon), ``test1`` (autumn afternoon),
  ``test2`` (winter morning).

Map frame: x along the avenue, y to its left, z up, metres; the road surface is z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from fusionloc.calib.target import TargetBoard
from fusionloc.calib.transforms import check_shape, transform_points
from fusionloc.errors import SimulationError
from fusionloc.rng import as_generator
from fusionloc.tools.sim_kernels import (
    TEX_ASPHALT,
    TEX_GRASS,
    TEX_PAVING,
    TEX_PLAIN,
    TEX_PLASTER,
    finish_hits,
    noise_tables,
    rays_into_boxes,
    reflectivities,
    sun_map_raster,
    textured_albedo,
)

F32 = NDArray[np.float32]

LANE_Y_M = 1.75           # centre of each driving lane
ROAD_HALF_M = 5.5         # driving lanes |y| < 3.5, parking strips 3.5 .. 5.5
SIDEWALK_OUT_M = 9.5
SIDEWALK_HEIGHT_M = 0.12
FACADE_Y_M = 12.0
FLOOR_HEIGHT_M = 3.2
BUILT_MARGIN_M = 25.0     # the avenue's paved ends reach 20 m beyond it
SUN_MAPS_KEPT = 2

PAINT_REFLECTIVITY = 1.5  # > 1: retro-reflective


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
        def plain(v: Any) -> Any:
            if isinstance(v, tuple):
                return [float(c) for c in v]
            return v if isinstance(v, (str, int)) else float(v)

        return {k: plain(v) for k, v in self.__dict__.items()}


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
}


def get_condition(name: str) -> Condition:
    """The named condition; :class:`SimulationError` names the valid ones otherwise."""
    try:
        return CONDITIONS[name]
    except KeyError:
        raise SimulationError(f"condition: expected one of {sorted(CONDITIONS)}, got {name!r}") from None


# --- mesh building -----------------------------------------------------------------------------
_BOX = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0)
_BOX_V = np.asarray(_BOX.vertices) - 0.5
_BOX_T = np.asarray(_BOX.triangles)
_CYL = o3d.geometry.TriangleMesh.create_cylinder(radius=1.0, height=1.0, resolution=8, split=1)
_CYL_V = np.asarray(_CYL.vertices)
_CYL_T = np.asarray(_CYL.triangles)
_BLOB = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_midpoint(1)
_BLOB_V = np.asarray(_BLOB.vertices) / np.linalg.norm(np.asarray(_BLOB.vertices), axis=1, keepdims=True)
_BLOB_T = np.asarray(_BLOB.triangles)


def _rot_z(yaw: float) -> NDArray[np.float64]:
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
        v = _BOX_V * np.asarray(size) @ _rot_z(yaw).T + np.asarray(center)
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


# --- hits and scenes ----------------------------------------------------------------------------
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
            gid = self.raycaster.add_triangles(o3d.core.Tensor(p.vertices), o3d.core.Tensor(p.triangles))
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

    def __init__(self, static_parts: list[Part], dynamic_parts: list[Part] = (), static: Layer | None = None
                 ) -> None:
        if not static_parts:
            raise SimulationError("scene: no geometry")
        self.static = Layer(static_parts) if static is None else static
        self.dynamic = Layer(dynamic_parts, self.static.end) if dynamic_parts else None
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


SUN_TEXEL_M = 0.05
SUN_MAP_MAX_TEXELS = 6_000_000   # coarser texels for long worlds


@dataclass(frozen=True)
class SunMap:
    """Exact sun-space height map of static triangles (see ``sim_kernels.sun_map_raster``): rows of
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


def box_corners(lo: NDArray[Any], hi: NDArray[Any]) -> NDArray[np.float64]:
    """The 8 corners (B,8,3) of axis-aligned boxes between ``lo`` (B,3) and ``hi`` (B,3)."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    return np.stack([np.where(np.array([i & 1, i & 2, i & 4], dtype=bool), hi, lo) for i in range(8)], axis=1)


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


# --- world ---------------------------------------------------------------------------------------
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
            _walker_mesh(mb, w.x_at(t_s, self.length_m), w.y_m, w.height_m, w.shirt_rgb)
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


def _walker_mesh(mb: MeshBuilder, x: float, y: float, height: float, shirt: tuple[float, float, float]) -> None:
    legs = 0.47 * height
    mb.box((x - 0.12, y - 0.18, 0.0), (x + 0.12, y + 0.18, legs), (0.12, 0.12, 0.18), 0.15)
    mb.box((x - 0.14, y - 0.22, legs), (x + 0.14, y + 0.22, 0.86 * height), shirt, 0.3)
    mb.box((x - 0.1, y - 0.09, 0.87 * height), (x + 0.1, y + 0.09, height), (0.55, 0.4, 0.3), 0.3)


def board_part(board: TargetBoard, T_map_board: NDArray[np.float64], thickness_m: float = 0.01) -> Part:
    """The board as a thin plate with four real circular holes, placed at ``T_map_board``.

    Each quadrant of the board is a rectangle around one hole centre; the annulus between the hole
    circle and the rectangle outline is split into quads along rays from the hole centre (the
    rectangle corners are among the ray angles, so every outer edge is straight).
    """
    w2, h2 = board.width_m / 2, board.height_m / 2
    front_v, front_t = [], []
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
    rng = as_generator(world_seed)
    L, half_w = float(length_m), float(width_m) / 2
    parts = [_ground(L, cond), _road(L), _sidewalks(L), _buildings(rng, L, half_w),
             _trees(as_generator([world_seed, 1]), L, cond), _street_furniture(as_generator([world_seed, 2]), L),
             _cars(as_generator([world_seed, 3]), L)]
    walker_rng = as_generator([world_seed, 4, list(CONDITIONS).index(cond.name) if cond.name in CONDITIONS else 9])
    walkers = tuple(
        Walker(float(walker_rng.uniform(0, L)), float(walker_rng.choice([-1, 1]) * walker_rng.uniform(6.2, 8.8)),
               float(walker_rng.choice([-1, 1]) * walker_rng.uniform(1.0, 1.6)), float(walker_rng.uniform(1.55, 1.9)),
               tuple(float(c) for c in walker_rng.uniform(0.05, 0.8, 3)))
        for _ in range(n_walkers))
    return World(int(world_seed), cond, L, float(width_m), tuple(parts), walkers)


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
                    ox, oy, _ = _rot_z(yaw) @ np.array([wx, wy, 0.0])
                    mb.oriented_box((cx + ox, cy + oy, 0.33), (0.65, 0.25, 0.65), yaw, (0.03, 0.03, 0.03), 0.05)
    return mb.part("cars")
