"""Ray-cast camera of the rig simulator.

API: ``render_camera(world, T_map_cam, camera, rng, *, t_s=0.0, condition=None) -> (H,W,3) uint8 RGB``.
One ray per pixel centre through ``camera.unproject`` (so plumb_bob distortion is exact; rays are
cached per camera), first hits from ``Scene.cast``, Lambert shading under the condition's sun with
cast shadows (shadow rays only for lit-facing hit pixels), hemispherical ambient light, a sky
gradient with a sun glow for misses, exposure, sRGB gamma and Gaussian sensor noise (a window of
a fixed bank of normal draws at an offset drawn from ``rng``). ``depth_image(world, T_map_cam,
camera)`` returns the ray-cast Euclidean range (H,W) in metres (inf = sky), the camera's view of
the same surfaces the LiDAR measures.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.transforms import check_shape, validate_transform
from fusionloc.rng import RngLike, as_generator
from fusionloc.tools.sim_world import Condition, World

SHADOW_OFFSET_M = 2e-3
NOISE_DN = 1.5              # sensor noise, standard deviation in 8-bit counts
_RAY_CACHE: dict[bytes, NDArray[np.float32]] = {}
_RAY_CACHE_SIZE = 4


def camera_rays(camera: CameraModel) -> NDArray[np.float32]:
    """Unit rays (H*W,3) float32 through every pixel centre, row-major; cached per camera."""
    key = repr((camera.model, camera.width, camera.height)).encode() + camera.K.tobytes() + camera.distortion.tobytes()
    rays = _RAY_CACHE.get(key)
    if rays is None:
        u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
        rays = camera.unproject(np.column_stack([u.ravel(), v.ravel()])).astype(np.float32)
        if len(_RAY_CACHE) >= _RAY_CACHE_SIZE:
            _RAY_CACHE.pop(next(iter(_RAY_CACHE)))
        _RAY_CACHE[key] = rays
    return rays


def _world_rays(T_map_cam: NDArray[np.float64], camera: CameraModel
                ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Rays (N,6) ``[origin, direction]`` in the map frame and the directions (N,3) alone, contiguous."""
    T = validate_transform(check_shape(T_map_cam, (4, 4), "T_map_cam"), "T_map_cam")
    dirs = _rotate(camera_rays(camera), T[:3, :3])
    rays = np.empty((len(dirs), 6), dtype=np.float32)
    rays[:, :3] = T[:3, 3]
    rays[:, 3:] = dirs
    return rays, dirs


def _rotate(vectors: NDArray[np.float32], R: NDArray[np.float64]) -> NDArray[np.float32]:
    """``vectors @ R.T`` for (N,3) float32 by OpenCV's per-row transform (no BLAS thread pool)."""
    return cv2.transform(vectors.reshape(-1, 1, 3), np.asarray(R, dtype=np.float32)).reshape(-1, 3)


def _dot(vectors: NDArray[np.float32], direction: NDArray[np.float32]) -> NDArray[np.float32]:
    """Row-wise dot products (N,) of (N,3) float32 vectors with one direction (3,)."""
    return cv2.transform(vectors.reshape(-1, 1, 3), direction.reshape(1, 3).astype(np.float32)).reshape(-1)


def depth_image(world: World, T_map_cam: NDArray[np.float64], camera: CameraModel,
                t_s: float = 0.0) -> NDArray[np.float32]:
    """Ray-cast Euclidean range (H,W) float32 in metres from the camera centre; inf where nothing is hit."""
    hits = world.scene_at(t_s).cast(_world_rays(T_map_cam, camera)[0])
    return hits.t.reshape(camera.height, camera.width)


def _gamma_lut() -> NDArray[np.float32]:
    """8-bit values of linear intensities 0..1 in 4096 steps (sRGB-like gamma 1/2.2)."""
    return (np.linspace(0.0, 1.0, GAMMA_LUT_SIZE) ** (1 / 2.2) * 255.0 + 0.5).astype(np.float32)


GAMMA_LUT_SIZE = 4096
_GAMMA_LUT = _gamma_lut()


NOISE_BANK_SLACK = 1 << 16
_NOISE_BANKS: dict[int, NDArray[np.float32]] = {}


def _sensor_noise(n: int, rng: np.random.Generator) -> NDArray[np.float32]:
    """``n`` Gaussian noise values (sigma NOISE_DN): a window at a random offset into a fixed bank of
    ``n + 65536`` normal draws, so each frame gets a fresh shift of the pattern at the cost of a slice."""
    bank = _NOISE_BANKS.get(n)
    if bank is None:
        bank = as_generator(n).standard_normal(n + NOISE_BANK_SLACK, dtype=np.float32) * np.float32(NOISE_DN)
        _NOISE_BANKS.clear()
        _NOISE_BANKS[n] = bank
    start = int(rng.integers(NOISE_BANK_SLACK))
    return bank[start:start + n]


def render_camera(world: World, T_map_cam: NDArray[np.float64], camera: CameraModel, rng: RngLike = None,
                  *, t_s: float = 0.0, condition: Condition | None = None) -> NDArray[np.uint8]:
    """Render the image (H,W,3) uint8 RGB seen by ``camera`` at pose ``T_map_cam`` at time ``t_s``."""
    cond = world.condition if condition is None else condition
    gen = as_generator(rng)
    scene = world.scene_at(t_s)
    rays, d = _world_rays(T_map_cam, camera)
    hits = scene.cast(rays)
    sun = cond.sun_dir_map().astype(np.float32)
    scale = np.float32(cond.exposure * (GAMMA_LUT_SIZE - 1))    # exposure, in lookup-table steps
    sun_rgb = np.asarray(cond.sun_rgb, dtype=np.float32) * scale
    horizon = np.asarray(cond.sky_horizon_rgb, dtype=np.float32) * scale
    zenith = np.asarray(cond.sky_zenith_rgb, dtype=np.float32) * scale
    hit = hits.hit
    # misses get t = 0 so that every array below stays finite; their colour is the sky
    points = d * np.where(hit, hits.t, np.float32(0.0))[:, None]
    points += rays[0, :3]
    normal = hits.normal
    albedo = scene.albedo_at(np.where(hit, hits.tri, 0), points)
    lambert = _dot(normal, sun)
    facing = np.flatnonzero(hit & (lambert > 0))
    shadow_rays = np.empty((len(facing), 6), dtype=np.float32)
    # np.take(axis=0) gathers rows several times faster than fancy indexing
    shadow_rays[:, :3] = np.take(points, facing, axis=0) + SHADOW_OFFSET_M * np.take(normal, facing, axis=0)
    shadow_rays[:, 3:] = sun
    # Lambert: L = albedo * (E_sun * max(n.s, 0) * visible + ambient * (0.6 + 0.4 n_z) * E_sky), as the
    # product of the per-pixel weights (sun, sky) with the 2x3 matrix of the two light colours
    weights = np.zeros((len(rays), 1, 2), dtype=np.float32)
    weights[facing, 0, 0] = np.where(scene.occluded(shadow_rays), 0.0, lambert[facing])
    weights[:, 0, 1] = cond.ambient * (0.6 + 0.4 * normal[:, 2])
    radiance = cv2.transform(weights, np.stack([sun_rgb, horizon], axis=1)).reshape(-1, 3)
    radiance *= albedo
    if not hit.all():
        miss = np.flatnonzero(~hit)
        dm = np.take(d, miss, axis=0)
        up = np.clip(dm[:, 2], 0.0, 1.0)[:, None] ** 0.6
        glow = np.clip(_dot(dm, sun), 0.0, 1.0) ** 64
        radiance[miss] = (1 - up) * horizon + up * zenith + glow[:, None] * sun_rgb
    # gamma (lookup table), sensor noise; radiance is >= 0 by construction
    level = np.minimum(radiance, np.float32(GAMMA_LUT_SIZE - 1)).astype(np.uint16)
    value = np.take(_GAMMA_LUT, level)
    value += _sensor_noise(value.size, gen).reshape(value.shape)
    return np.clip(value, 0, 255).astype(np.uint8).reshape(camera.height, camera.width, 3)
