"""Compiled per-pixel loops (numba) of the rig simulator: procedural textures and camera shading.

One implementation of the textures (value noise, lane paint, paving joints) serves both the
vectorised ``Scene.albedo_at`` / ``reflectivity_at`` and the fused camera kernel, which turns the
first hits of all pixel rays into 8-bit RGB in one pass. Cast shadows of the static world come from
an exact sun-space height map (``sun_map_raster``, built once per world and sun direction): a texel
that one triangle covers above all others tells the exact height of the highest surface on every sun
ray through it, so a hit point clearly above or below it is lit or shadowed; elsewhere a point
clearly above a plane that bounds every surface of its texel (e.g. where coplanar triangles meet)
is lit. The pixels it leaves open (near silhouette edges, under dynamic objects) get an exact
shadow ray. The loops run on the calling thread: next to Open3D's own ray-casting threads,
numba's parallel loops (workqueue layer) measured slower on a busy 2-core machine (3.2 vs 3.8
frames/s). The camera kernels release the GIL so that the camera shades one span of pixels while
Open3D casts the next.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# texture kinds (per triangle), shared with the scene's materials
TEX_PLAIN, TEX_GRASS, TEX_ASPHALT, TEX_PAVING, TEX_PLASTER = range(5)
LANE_EDGE_M = 3.5
PAINT_ALBEDO = 0.85
NOISE_TABLE_SIZE = 256       # value-noise lattice, repeats every 256 cells
NOISE_SALTS = (11, 12, 21, 31, 41)   # one lattice per texture layer, index = position in this tuple
MAX_SUN_SLOPE = 1e3          # height change per metre across the sun plane (the surface within 0.06 deg of the sun)
SUN_MAP_TOLERANCE_M = 1e-4   # float32 height rounding; far below the decision margin
SUN_MARGIN_M = 1e-3          # decisions from the sun map need this clearance, the rest get an exact shadow ray
SUN_LIT, SUN_SHADOW, SUN_UNKNOWN = 0, 1, 2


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


@njit(cache=True, inline="always")
def _chord(xa: float, ya: float, xb: float, yb: float, xc: float, yc: float, y: float) -> tuple[float, float]:
    """x-interval of triangle (a, b, c) on the line at height ``y``; (inf, -inf) where it misses."""
    lo, hi = np.inf, -np.inf
    for x0, y0, x1, y1 in ((xa, ya, xb, yb), (xb, yb, xc, yc), (xc, yc, xa, ya)):
        if min(y0, y1) <= y <= max(y0, y1):
            if y0 == y1:
                lo, hi = min(lo, x0, x1), max(hi, x0, x1)
            else:
                x = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
                lo, hi = min(lo, x), max(hi, x)
    return lo, hi


RASTER_COVER, RASTER_BOUNDS, RASTER_BELOW = range(3)   # the passes of sun_map_raster


@njit(cache=True, inline="always")
def _plane_min(c0: float, c1: float, c2: float, x0: float, y0: float, texel: float) -> float:
    """Minimum of the plane c0 + c1 a + c2 b over the texel [x0, x0 + texel] x [y0, y0 + texel] (a corner)."""
    return c0 + c1 * x0 + c2 * y0 + min(c1 * texel, 0.0) + min(c2 * texel, 0.0)


@njit(cache=True, inline="always")
def _plane_max(c0: float, c1: float, c2: float, x0: float, y0: float, texel: float) -> float:
    """Maximum of the plane c0 + c1 a + c2 b over the texel [x0, x0 + texel] x [y0, y0 + texel] (a corner)."""
    return c0 + c1 * x0 + c2 * y0 + max(c1 * texel, 0.0) + max(c2 * texel, 0.0)


@njit(cache=True)
def _raster_pass(ab: np.ndarray, h: np.ndarray, triangles: np.ndarray, plane: np.ndarray, valid: np.ndarray,
                 a0: float, b0: float, texel: float, top: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                 conflict: np.ndarray, highest: np.ndarray, highest_high: np.ndarray, stage: int) -> None:
    """One pass over the triangles' texels (rows along b, columns along a).

    RASTER_COVER: the highest lower bound of the triangles that contain the whole texel into ``lower``
    and their index into ``top``. RASTER_BOUNDS: the highest upper bound of every other triangle over
    its part of the texel into ``upper``, ``conflict`` where such a triangle may rise above the cover
    (neither its top vertex is below the cover's lowest corner nor its plane below the cover's plane
    at all four corners), and the triangle with a plane and the highest upper bound into ``highest``.
    RASTER_BELOW (texels without a cover): ``highest`` is cleared (-1) where another triangle may rise
    above its plane, so that a kept plane bounds every surface of the texel from above."""
    nb, na = top.shape
    for k in range(len(triangles)):
        if stage == RASTER_COVER and not valid[k]:
            continue
        ia, ib, ic = triangles[k, 0], triangles[k, 1], triangles[k, 2]
        xa, ya, xb, yb, xc, yc = ab[ia, 0], ab[ia, 1], ab[ib, 0], ab[ib, 1], ab[ic, 0], ab[ic, 1]
        h_max = max(h[ia], h[ib], h[ic])
        c0, c1, c2 = plane[k, 0], plane[k, 1], plane[k, 2]
        r0 = max(int(np.floor((min(ya, yb, yc) - b0) / texel)), 0)
        r1 = min(int(np.floor((max(ya, yb, yc) - b0) / texel)), nb - 1)
        for r in range(r0, r1 + 1):
            y0 = b0 + r * texel
            y1 = y0 + texel
            lo0, hi0 = _chord(xa, ya, xb, yb, xc, yc, y0)
            lo1, hi1 = _chord(xa, ya, xb, yb, xc, yc, y1)
            if stage == RASTER_COVER:   # the texel's four corners inside the triangle: within both chords
                if lo0 > hi0 or lo1 > hi1:
                    continue
                c_lo = int(np.ceil((max(lo0, lo1) - a0) / texel))
                c_hi = int(np.floor((min(hi0, hi1) - a0) / texel)) - 1
            else:          # the triangle's part in the row: both chords and the vertices between them
                lo, hi = min(lo0, lo1), max(hi0, hi1)
                for x, y in ((xa, ya), (xb, yb), (xc, yc)):
                    if y0 <= y <= y1:
                        lo, hi = min(lo, x), max(hi, x)
                if lo > hi:
                    continue
                c_lo = int(np.floor((lo - a0) / texel))
                c_hi = int(np.floor((hi - a0) / texel))
            for c in range(max(c_lo, 0), min(c_hi, na - 1) + 1):
                x0 = a0 + c * texel
                if stage == RASTER_COVER:
                    low = _plane_min(c0, c1, c2, x0, y0, texel)
                    if low > lower[r, c]:
                        lower[r, c] = low
                        top[r, c] = k
                    continue
                t = top[r, c]
                if stage == RASTER_BELOW:
                    p = highest[r, c]
                    if t >= 0 or p < 0 or p == k:
                        continue
                    # min over the texel of (plane p - surface k) must not be negative
                    if valid[k]:
                        gap = _plane_min(plane[p, 0] - c0, plane[p, 1] - c1, plane[p, 2] - c2, x0, y0, texel)
                    else:
                        gap = _plane_min(plane[p, 0], plane[p, 1], plane[p, 2], x0, y0, texel) - h_max
                    if gap < -SUN_MAP_TOLERANCE_M:
                        highest[r, c] = -1
                    continue
                high = h_max
                if valid[k]:
                    high = min(high, _plane_max(c0, c1, c2, x0, y0, texel))
                    if high > highest_high[r, c]:
                        highest_high[r, c] = high
                        highest[r, c] = k
                if t == k:
                    continue
                upper[r, c] = max(upper[r, c], high)
                if t >= 0 and not conflict[r, c] and high > lower[r, c] + SUN_MAP_TOLERANCE_M:
                    gap = _plane_min(plane[t, 0] - c0, plane[t, 1] - c1, plane[t, 2] - c2, x0, y0, texel)
                    conflict[r, c] = not valid[k] or gap < -SUN_MAP_TOLERANCE_M


@njit(cache=True)
def sun_map_raster(ab: np.ndarray, h: np.ndarray, triangles: np.ndarray, a0: float, b0: float, texel: float,
                   na: int, nb: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact height map of the triangles (T,3) seen from the sun: vertices at sun-plane coordinates ``ab``
    (V,2) and height ``h`` (V,) towards the sun, texels of ``texel`` metres from (a0, b0).

    Returns ``top`` (nb,na) int32, ``bound`` (nb,na) float32, ``below`` (nb,na) int32 and ``plane``
    (T,3) float64 (height h = c0 + c1 a + c2 b of each triangle). Where ``top >= 0`` one triangle
    covers the whole texel above every other, so the highest surface of any sun ray through the texel
    is on its plane; elsewhere every surface in the texel is below ``bound`` (-inf: none) and, where
    ``below >= 0``, below the plane of triangle ``below`` (e.g. coplanar triangles meeting in the texel).
    """
    n = len(triangles)
    plane = np.zeros((n, 3))
    valid = np.zeros(n, dtype=np.bool_)
    for k in range(n):
        ia, ib, ic = triangles[k, 0], triangles[k, 1], triangles[k, 2]
        ua, va = ab[ib, 0] - ab[ia, 0], ab[ib, 1] - ab[ia, 1]
        ub, vb = ab[ic, 0] - ab[ia, 0], ab[ic, 1] - ab[ia, 1]
        det = ua * vb - ub * va
        if det == 0.0:
            continue
        dha, dhb = h[ib] - h[ia], h[ic] - h[ia]
        c1, c2 = (dha * vb - dhb * va) / det, (ua * dhb - ub * dha) / det
        if max(abs(c1), abs(c2)) > MAX_SUN_SLOPE:     # (nearly) edge-on to the sun: no usable plane
            continue
        plane[k, 0], plane[k, 1], plane[k, 2] = h[ia] - c1 * ab[ia, 0] - c2 * ab[ia, 1], c1, c2
        valid[k] = True
    top = np.full((nb, na), -1, dtype=np.int32)
    lower = np.full((nb, na), -np.inf, dtype=np.float32)
    upper = np.full((nb, na), -np.inf, dtype=np.float32)
    conflict = np.zeros((nb, na), dtype=np.bool_)
    highest = np.full((nb, na), -1, dtype=np.int32)
    highest_high = np.full((nb, na), -np.inf)
    for stage in (RASTER_COVER, RASTER_BOUNDS):
        _raster_pass(ab, h, triangles, plane, valid, a0, b0, texel, top, lower, upper, conflict, highest,
                     highest_high, stage)
    for r in range(nb):
        for c in range(na):
            k = top[r, c]
            if k < 0:
                continue
            x0, y0 = a0 + c * texel, b0 + r * texel   # every surface of the texel is below the cover's top corner
            upper[r, c] = max(upper[r, c], _plane_max(plane[k, 0], plane[k, 1], plane[k, 2], x0, y0, texel))
            if conflict[r, c]:
                top[r, c] = -1
    _raster_pass(ab, h, triangles, plane, valid, a0, b0, texel, top, lower, upper, conflict, highest,
                 highest_high, RASTER_BELOW)
    return top, upper, highest, plane


@njit(cache=True, inline="always")
def sun_lookup(a: float, b: float, h: float, a0: float, b0: float, inv_texel: float, texels: np.ndarray,
               plane: np.ndarray) -> int:
    """Static visibility of the sun from sun-space point (a, b, h): SUN_LIT, SUN_SHADOW or SUN_UNKNOWN.
    ``texels`` (nb,na,2) float32 holds each texel's bound and triangle code (see ``SunMap``)."""
    fc, fr = np.floor((a - a0) * inv_texel), np.floor((b - b0) * inv_texel)
    if not (0 <= fr < texels.shape[0] and 0 <= fc < texels.shape[1]):
        return SUN_UNKNOWN
    r, c = int(fr), int(fc)
    k = int(texels[r, c, 1])
    if k >= 0:
        surface = plane[k, 0] + plane[k, 1] * a + plane[k, 2] * b
        if surface > h + SUN_MARGIN_M:
            return SUN_SHADOW
        if surface < h - SUN_MARGIN_M:
            return SUN_LIT
        return SUN_UNKNOWN
    if k <= -2:             # every surface of the texel is below the plane of triangle -k - 2
        p = -k - 2
        if h > plane[p, 0] + plane[p, 1] * a + plane[p, 2] * b + SUN_MARGIN_M:
            return SUN_LIT
    return SUN_LIT if h > texels[r, c, 0] + SUN_MARGIN_M else SUN_UNKNOWN


@njit(cache=True, inline="always")
def _shade_hit(out: np.ndarray, noise: np.ndarray, i: int, r: float, g: float, b: float, cos_lit: float,
               nz: float, sun_rgb: np.ndarray, horizon: np.ndarray, ambient: float, gamma_lut: np.ndarray) -> None:
    """Lambert: L = albedo * (E_sun * max(n.s, 0) * visible + ambient * (0.6 + 0.4 n_z) * E_sky), then sRGB
    gamma (lookup table in radiance steps) and sensor noise -> out[i] uint8."""
    top = len(gamma_lut) - 1
    sky = ambient * (0.6 + 0.4 * nz)
    for c, alb in enumerate((r, g, b)):
        level = alb * (cos_lit * sun_rgb[c] + sky * horizon[c])
        value = gamma_lut[min(int(level), top)] + noise[3 * i + c]
        out[i, c] = np.uint8(min(max(value, 0.0), 255.0))


@njit(cache=True, nogil=True)
def camera_pass(rays: np.ndarray, t: np.ndarray, tri: np.ndarray, normal: np.ndarray, albedo: np.ndarray,
                texture: np.ndarray, tables: np.ndarray, sun: np.ndarray, shadow_offset_m: float,
                sun_basis: np.ndarray, a0: float, b0: float, inv_texel: float, texels: np.ndarray,
                plane: np.ndarray, dynamic_boxes: np.ndarray, sun_rgb: np.ndarray, horizon: np.ndarray,
                zenith: np.ndarray, ambient: float, gamma_lut: np.ndarray, noise: np.ndarray, out: np.ndarray,
                sunlit: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Shade every pixel (N rays, first hits) into ``out`` (N,3) uint8 in one pass, except the K sun-facing
    hits whose sun visibility the static sun map leaves open (near shadow edges, or under a dynamic
    object's sun-space box ``dynamic_boxes`` (B,5) [a_lo a_hi b_lo b_hi h_hi]): their pixel indices (K,),
    shadow rays (K,6) from the hit nudged along the normal, albedo (K,3) and n.s (K,) are returned for
    :func:`shade_pending`. ``sunlit`` (N,) uint8 is set to 1 where the sun is visible and n.s > 0.

    Sky where nothing is hit: horizon-to-zenith gradient by elevation^0.6 plus a sun glow (d.s)^64.
    """
    n = len(t)
    pending = np.empty(n, dtype=np.int64)
    shadow = np.empty((n, 6), dtype=np.float32)
    pending_albedo = np.empty((n, 3), dtype=np.float32)
    pending_cos = np.empty(n, dtype=np.float32)
    top_level = len(gamma_lut) - 1
    k = 0
    for i in range(n):
        sunlit[i] = 0
        g = tri[i]
        if g < 0:
            dx, dy, dz = rays[i, 3], rays[i, 4], rays[i, 5]
            up = min(max(dz, 0.0), 1.0) ** 0.6
            glow = min(max(dx * sun[0] + dy * sun[1] + dz * sun[2], 0.0), 1.0)
            for _ in range(6):             # glow ** 64 by squaring
                glow *= glow
            for c in range(3):
                level = (1 - up) * horizon[c] + up * zenith[c] + glow * sun_rgb[c]
                value = gamma_lut[min(int(level), top_level)] + noise[3 * i + c]
                out[i, c] = np.uint8(min(max(value, 0.0), 255.0))
            continue
        px = rays[i, 0] + t[i] * rays[i, 3]
        py = rays[i, 1] + t[i] * rays[i, 4]
        pz = rays[i, 2] + t[i] * rays[i, 5]
        f = texture_factor(texture[g], px, py, pz, tables)
        r = np.float32(PAINT_ALBEDO if f < 0 else albedo[g, 0] * f)
        gr = np.float32(PAINT_ALBEDO if f < 0 else albedo[g, 1] * f)
        b = np.float32(PAINT_ALBEDO if f < 0 else albedo[g, 2] * f)
        cs = normal[i, 0] * sun[0] + normal[i, 1] * sun[1] + normal[i, 2] * sun[2]
        if cs <= 0:
            _shade_hit(out, noise, i, r, gr, b, np.float32(0.0), normal[i, 2], sun_rgb, horizon, ambient, gamma_lut)
            continue
        qx = px + shadow_offset_m * normal[i, 0]
        qy = py + shadow_offset_m * normal[i, 1]
        qz = pz + shadow_offset_m * normal[i, 2]
        sa = sun_basis[0, 0] * qx + sun_basis[0, 1] * qy + sun_basis[0, 2] * qz
        sb = sun_basis[1, 0] * qx + sun_basis[1, 1] * qy + sun_basis[1, 2] * qz
        sh = sun_basis[2, 0] * qx + sun_basis[2, 1] * qy + sun_basis[2, 2] * qz
        state = sun_lookup(sa, sb, sh, a0, b0, inv_texel, texels, plane)
        if state == SUN_LIT:
            for j in range(dynamic_boxes.shape[0]):
                if (dynamic_boxes[j, 0] <= sa <= dynamic_boxes[j, 1]
                        and dynamic_boxes[j, 2] <= sb <= dynamic_boxes[j, 3] and sh <= dynamic_boxes[j, 4]):
                    state = SUN_UNKNOWN
                    break
        if state == SUN_UNKNOWN:
            pending[k] = i
            shadow[k, 0], shadow[k, 1], shadow[k, 2] = qx, qy, qz
            shadow[k, 3], shadow[k, 4], shadow[k, 5] = sun[0], sun[1], sun[2]
            pending_albedo[k, 0], pending_albedo[k, 1], pending_albedo[k, 2] = r, gr, b
            pending_cos[k] = cs
            k += 1
            continue
        lit = state == SUN_LIT
        sunlit[i] = lit
        _shade_hit(out, noise, i, r, gr, b, cs if lit else np.float32(0.0), normal[i, 2], sun_rgb, horizon,
                   ambient, gamma_lut)
    return pending[:k], shadow[:k], pending_albedo[:k], pending_cos[:k]


@njit(cache=True, nogil=True)
def shade_pending(pending: np.ndarray, pending_albedo: np.ndarray, pending_cos: np.ndarray, occluded: np.ndarray,
                  normal: np.ndarray, sun_rgb: np.ndarray, horizon: np.ndarray, ambient: float,
                  gamma_lut: np.ndarray, noise: np.ndarray, out: np.ndarray, sunlit: np.ndarray) -> None:
    """Shade the pixels :func:`camera_pass` left open, with their exact shadow-ray answers ``occluded`` (K,)."""
    for k in range(len(pending)):
        i = pending[k]
        lit = not occluded[k]
        sunlit[i] = lit
        _shade_hit(out, noise, i, pending_albedo[k, 0], pending_albedo[k, 1], pending_albedo[k, 2],
                   pending_cos[k] if lit else np.float32(0.0), normal[i, 2], sun_rgb, horizon, ambient, gamma_lut)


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


@njit(cache=True)
def pixels_in_rects(image_xy: np.ndarray, row_lo: np.ndarray, row_hi: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Flat indices, increasing, of the pixels whose normalised image coordinates ``image_xy`` (H,W,2) lie
    in any rectangle (B,4) ``[x_lo x_hi y_lo y_hi]``; rows whose y range ``row_lo``..``row_hi`` (H,)
    misses every rectangle are skipped."""
    h, w = image_xy.shape[0], image_xy.shape[1]
    out = np.empty(h * w, dtype=np.int64)
    k = 0
    for r in range(h):
        near = False
        for b in range(rects.shape[0]):
            near |= row_hi[r] >= rects[b, 2] and row_lo[r] <= rects[b, 3]
        if not near:
            continue
        for c in range(w):
            x, y = image_xy[r, c, 0], image_xy[r, c, 1]
            for b in range(rects.shape[0]):
                if rects[b, 0] <= x <= rects[b, 1] and rects[b, 2] <= y <= rects[b, 3]:
                    out[k] = r * w + c
                    k += 1
                    break
    return out[:k]
