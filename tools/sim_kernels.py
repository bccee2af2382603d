"""Compiled per-pixel loops (numba) of the rig simulator: procedural textures and camera shading.

One implementation of the textures (value noise, lane paint, paving joints) serves both the
vectorised ``Scene.albedo_at`` / ``reflectivity_at`` and the fused camera kernels, which turn the
first hits of all pixel rays into shadow rays and then into 8-bit RGB in two passes without
temporaries per pixel. The loops run on the calling thread: next to Open3D's own ray-casting threads,
numba's parallel loops (workqueue layer) measured slower on a busy 2-core machine (3.2 vs 3.8 frames/s).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# texture kinds (per triangle), shared with sim_world
TEX_PLAIN, TEX_GRASS, TEX_ASPHALT, TEX_PAVING, TEX_PLASTER = range(5)
LANE_EDGE_M = 3.5
PAINT_ALBEDO = 0.85
NOISE_TABLE_SIZE = 256       # value-noise lattice, repeats every 256 cells
NOISE_SALTS = (11, 12, 21, 31, 41)   # one lattice per texture layer, index = position in this tuple


def noise_tables() -> np.ndarray:
    """The fixed random lattices (len(NOISE_SALTS), 256, 256) float32 in [0, 1)."""
    return np.stack([np.random.default_rng(salt).random((NOISE_TABLE_SIZE, NOISE_TABLE_SIZE), dtype=np.float32)
                     for salt in NOISE_SALTS])


@njit(cache=True, inline="always")
def value_noise(x: float, y: float, inv_cell: float, table: np.ndarray) -> float:
    """Bilinear value noise in [0, 1) at (x, y) metres on a 1/inv_cell grid, wrapping at the lattice size."""
    gx, gy = x * inv_cell, y * inv_cell
    fx, fy = np.floor(gx), np.floor(gy)
    ax, ay = gx - fx, gy - fy
    c0, r0 = int(fx) & (NOISE_TABLE_SIZE - 1), int(fy) & (NOISE_TABLE_SIZE - 1)
    c1, r1 = (c0 + 1) & (NOISE_TABLE_SIZE - 1), (r0 + 1) & (NOISE_TABLE_SIZE - 1)
    top = table[r0, c0] + ax * (table[r0, c1] - table[r0, c0])
    bottom = table[r1, c0] + ax * (table[r1, c1] - table[r1, c0])
    return top + ay * (bottom - top)


@njit(cache=True, inline="always")
def lane_marking(x: float, y: float) -> bool:
    """Dashed centre line (3 m on, 3 m off) and solid lane edge lines, 0.15 m wide."""
    if abs(y) < 0.075 and (x % 6.0) < 3.0:
        return True
    return abs(abs(y) - (LANE_EDGE_M - 0.1)) < 0.075


@njit(cache=True, inline="always")
def texture_factor(kind: int, x: float, y: float, z: float, tables: np.ndarray) -> float:
    """Albedo factor of a texture kind at a map point; < 0 marks lane paint (albedo PAINT_ALBEDO)."""
    if kind == TEX_GRASS:
        return 0.7 + 0.5 * value_noise(x, y, 1 / 0.35, tables[0]) + 0.2 * value_noise(x, y, 1 / 2.0, tables[1])
    if kind == TEX_ASPHALT:
        if lane_marking(x, y):
            return -1.0
        return 0.85 + 0.3 * value_noise(x, y, 1 / 0.15, tables[2])
    if kind == TEX_PAVING:
        # 0.5 m slabs with dark joints
        gx, gy = abs(((x + 0.25) % 0.5) - 0.25), abs(((y + 0.25) % 0.5) - 0.25)
        if min(gx, gy) > 0.235:
            return 0.9 + 0.2 * value_noise(x, y, 1 / 0.5, tables[3])
        return 0.55
    if kind == TEX_PLASTER:
        return 0.9 + 0.2 * value_noise(x + y, z, 1 / 0.4, tables[4])
    return 1.0


@njit(cache=True)
def textured_albedo(tri: np.ndarray, points: np.ndarray, albedo: np.ndarray, texture: np.ndarray,
                    tables: np.ndarray) -> np.ndarray:
    """Albedo (N,3) float32 at points (N,3) on triangles ``tri`` (N,) from per-triangle tables."""
    out = np.empty((len(tri), 3), dtype=np.float32)
    for i in range(len(tri)):
        k = tri[i]
        f = texture_factor(texture[k], points[i, 0], points[i, 1], points[i, 2], tables)
        for c in range(3):
            out[i, c] = PAINT_ALBEDO if f < 0 else albedo[k, c] * f
    return out


@njit(cache=True, inline="always")
def surface_reflectivity(g: int, x: float, y: float, reflectivity: np.ndarray, texture: np.ndarray,
                         paint_reflectivity: float) -> float:
    """LiDAR reflectivity of triangle ``g`` at map (x, y): its material's, or the lane paint's on asphalt."""
    if texture[g] == TEX_ASPHALT and lane_marking(x, y):
        return paint_reflectivity
    return reflectivity[g]


@njit(cache=True)
def reflectivities(tri: np.ndarray, points: np.ndarray, reflectivity: np.ndarray, texture: np.ndarray,
                   paint_reflectivity: float) -> np.ndarray:
    """:func:`surface_reflectivity` (N,) float32 at points (N,3) on triangles ``tri`` (N,)."""
    out = np.empty(len(tri), dtype=np.float32)
    for i in range(len(tri)):
        out[i] = surface_reflectivity(tri[i], points[i, 0], points[i, 1], reflectivity, texture, paint_reflectivity)
    return out


@njit(cache=True)
def lidar_hits(rays: np.ndarray, t: np.ndarray, tri: np.ndarray, normal: np.ndarray, reflectivity: np.ndarray,
               texture: np.ndarray, paint_reflectivity: float, min_range_m: float, max_range_m: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The K beams (N,6) that hit within the range limits: indices (K,), range (K,) float64, |cosine of
    incidence| (K,) float32 and reflectivity (K,) float32 at the hit point."""
    n = len(t)
    idx = np.empty(n, dtype=np.int64)
    range_m = np.empty(n, dtype=np.float64)
    cos_inc = np.empty(n, dtype=np.float32)
    refl = np.empty(n, dtype=np.float32)
    k = 0
    for i in range(n):
        g = tri[i]
        r = np.float64(t[i])
        if g < 0 or r < min_range_m or r > max_range_m:
            continue
        idx[k] = i
        range_m[k] = r
        cos_inc[k] = abs(normal[i, 0] * rays[i, 3] + normal[i, 1] * rays[i, 4] + normal[i, 2] * rays[i, 5])
        refl[k] = surface_reflectivity(g, rays[i, 0] + t[i] * rays[i, 3], rays[i, 1] + t[i] * rays[i, 4],
                                       reflectivity, texture, paint_reflectivity)
        k += 1
    return idx[:k], range_m[:k], cos_inc[:k], refl[:k]


@njit(cache=True)
def world_rays(rays_cam: np.ndarray, R: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Rays (N,6) float32 ``[origin, R @ d]`` from camera-frame unit rays (N,3)."""
    out = np.empty((rays_cam.shape[0], 6), dtype=np.float32)
    for i in range(rays_cam.shape[0]):
        dx, dy, dz = rays_cam[i, 0], rays_cam[i, 1], rays_cam[i, 2]
        for r in range(3):
            out[i, r] = origin[r]
            out[i, 3 + r] = R[r, 0] * dx + R[r, 1] * dy + R[r, 2] * dz
    return out


@njit(cache=True)
def surface_pass(rays: np.ndarray, t: np.ndarray, tri: np.ndarray, normal: np.ndarray, albedo: np.ndarray,
                 texture: np.ndarray, tables: np.ndarray, sun: np.ndarray, shadow_offset_m: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """First pass over the pixels: textured albedo (N,3) and Lambert cosine n.s (N,) of each hit (0 for
    misses and for surfaces facing away from the sun), and, for the K hits facing the sun, their pixel
    indices (K,) and shadow rays (K,6) towards the sun from the hit point nudged along the normal."""
    n = len(t)
    alb = np.zeros((n, 3), dtype=np.float32)
    cos_sun = np.zeros(n, dtype=np.float32)
    facing = np.empty(n, dtype=np.int64)
    shadow = np.empty((n, 6), dtype=np.float32)
    k = 0
    for i in range(n):
        g = tri[i]
        if g < 0:
            continue
        px = rays[i, 0] + t[i] * rays[i, 3]
        py = rays[i, 1] + t[i] * rays[i, 4]
        pz = rays[i, 2] + t[i] * rays[i, 5]
        f = texture_factor(texture[g], px, py, pz, tables)
        for c in range(3):
            alb[i, c] = PAINT_ALBEDO if f < 0 else albedo[g, c] * f
        cs = normal[i, 0] * sun[0] + normal[i, 1] * sun[1] + normal[i, 2] * sun[2]
        if cs > 0:
            cos_sun[i] = cs
            facing[k] = i
            shadow[k, 0] = px + shadow_offset_m * normal[i, 0]
            shadow[k, 1] = py + shadow_offset_m * normal[i, 1]
            shadow[k, 2] = pz + shadow_offset_m * normal[i, 2]
            shadow[k, 3], shadow[k, 4], shadow[k, 5] = sun[0], sun[1], sun[2]
            k += 1
    return alb, cos_sun, facing[:k], shadow[:k]


@njit(cache=True)
def shade_pass(rays: np.ndarray, tri: np.ndarray, normal: np.ndarray, alb: np.ndarray, cos_sun: np.ndarray,
               sun: np.ndarray, sun_rgb: np.ndarray, horizon: np.ndarray, zenith: np.ndarray, ambient: float,
               gamma_lut: np.ndarray, noise: np.ndarray, out: np.ndarray) -> None:
    """Second pass: radiance in lookup-table steps, sRGB gamma, sensor noise -> ``out`` (N,3) uint8.

    ``cos_sun`` holds n.s for lit pixels and 0 in shadow. Lambert:
    L = albedo * (E_sun * max(n.s, 0) * visible + ambient * (0.6 + 0.4 n_z) * E_sky); sky where
    nothing is hit: horizon-to-zenith gradient by elevation^0.6 plus a sun glow (d.s)^64.
    """
    top = len(gamma_lut) - 1
    for i in range(len(tri)):
        if tri[i] >= 0:
            sky = ambient * (0.6 + 0.4 * normal[i, 2])
            for c in range(3):
                level = alb[i, c] * (cos_sun[i] * sun_rgb[c] + sky * horizon[c])
                value = gamma_lut[min(int(level), top)] + noise[3 * i + c]
                out[i, c] = np.uint8(min(max(value, 0.0), 255.0))
        else:
            dx, dy, dz = rays[i, 3], rays[i, 4], rays[i, 5]
            up = min(max(dz, 0.0), 1.0) ** 0.6
            glow = min(max(dx * sun[0] + dy * sun[1] + dz * sun[2], 0.0), 1.0)
            for _ in range(6):             # glow ** 64 by squaring
                glow *= glow
            for c in range(3):
                level = (1 - up) * horizon[c] + up * zenith[c] + glow * sun_rgb[c]
                value = gamma_lut[min(int(level), top)] + noise[3 * i + c]
                out[i, c] = np.uint8(min(max(value, 0.0), 255.0))


@njit(cache=True)
def finish_hits(rays: np.ndarray, geometry_ids: np.ndarray, primitive_ids: np.ndarray, normal: np.ndarray,
                offsets: np.ndarray, invalid_id: int) -> np.ndarray:
    """Flat triangle index (N,) int64 of each hit (-1 = miss) from Open3D's geometry and primitive ids;
    flips ``normal`` (N,3) in place to face the ray."""
    tri = np.empty(len(geometry_ids), dtype=np.int64)
    for i in range(len(geometry_ids)):
        g = geometry_ids[i]
        if g == invalid_id:
            tri[i] = -1
            continue
        tri[i] = offsets[g] + primitive_ids[i]
        if normal[i, 0] * rays[i, 3] + normal[i, 1] * rays[i, 4] + normal[i, 2] * rays[i, 5] > 0:
            for c in range(3):
                normal[i, c] = -normal[i, c]
    return tri


@njit(cache=True, inline="always")
def _lesser(a: float, b: float) -> float:
    return a if a < b else b


@njit(cache=True, inline="always")
def _greater(a: float, b: float) -> float:
    return a if a > b else b


@njit(cache=True, error_model="numpy")
def rays_into_boxes(rays: np.ndarray, t_max: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """True (N,) where ray i (N,6) enters any axis-aligned box (B,3)..(B,3) before ``t_max[i]`` (slab test
    with the reciprocal direction; a zero component gives infinite slab distances)."""
    n = rays.shape[0]
    inv = np.empty((3, n), dtype=np.float32)
    org = np.empty((3, n), dtype=np.float32)
    for i in range(n):
        for a in range(3):
            inv[a, i] = np.float32(1.0) / rays[i, 3 + a]
            org[a, i] = rays[i, a]
    out = np.zeros(n, dtype=np.uint8)
    zero = np.float32(0.0)
    for b in range(lo.shape[0]):           # boxes outermost: a branch-free inner loop over the rays
        lx, ly, lz, hx, hy, hz = lo[b, 0], lo[b, 1], lo[b, 2], hi[b, 0], hi[b, 1], hi[b, 2]
        for i in range(n):
            x0, x1 = (lx - org[0, i]) * inv[0, i], (hx - org[0, i]) * inv[0, i]
            y0, y1 = (ly - org[1, i]) * inv[1, i], (hy - org[1, i]) * inv[1, i]
            z0, z1 = (lz - org[2, i]) * inv[2, i], (hz - org[2, i]) * inv[2, i]
            t0 = _greater(_greater(_lesser(x0, x1), _lesser(y0, y1)), _greater(_lesser(z0, z1), zero))
            t1 = _lesser(_lesser(_greater(x0, x1), _greater(y0, y1)), _lesser(_greater(z0, z1), t_max[i]))
            out[i] |= t0 <= t1
    return out.view(np.bool_)
