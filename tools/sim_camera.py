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

import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.transforms import check_shape, validate_transform
from fusionloc.rng import RngLike, as_generator
from fusionloc.tools.sim_kernels import shade_pass, surface_pass, world_rays
from fusionloc.tools.sim_world import NOISE_TABLES, Condition, World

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


def _world_rays(T_map_cam: NDArray[np.float64], camera: CameraModel) -> NDArray[np.float32]:
    """Rays (N,6) ``[origin, direction]`` in the map frame through every pixel centre."""
    T = validate_transform(check_shape(T_map_cam, (4, 4), "T_map_cam"), "T_map_cam")
    return world_rays(camera_rays(camera), T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32))


def depth_image(world: World, T_map_cam: NDArray[np.float64], camera: CameraModel,
                t_s: float = 0.0) -> NDArray[np.float32]:
    """Ray-cast Euclidean range (H,W) float32 in metres from the camera centre; inf where nothing is hit."""
    hits = world.scene_at(t_s).cast(_world_rays(T_map_cam, camera))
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
    rays = _world_rays(T_map_cam, camera)
    hits = scene.cast(rays)
    sun = cond.sun_dir_map().astype(np.float32)
    scale = np.float32(cond.exposure * (GAMMA_LUT_SIZE - 1))    # exposure, in lookup-table steps
    # cast shadows: shadow rays only for hit pixels facing the sun
    albedo, cos_sun, facing, shadow = surface_pass(rays, hits.t, hits.tri, hits.normal, scene.albedo, scene.texture,
                                                   NOISE_TABLES, sun, SHADOW_OFFSET_M)
    cos_sun[facing[scene.occluded(shadow)]] = 0.0
    image = np.empty((camera.height, camera.width, 3), dtype=np.uint8)
    shade_pass(rays, hits.tri, hits.normal, albedo, cos_sun, sun, np.asarray(cond.sun_rgb, dtype=np.float32) * scale,
               np.asarray(cond.sky_horizon_rgb, dtype=np.float32) * scale,
               np.asarray(cond.sky_zenith_rgb, dtype=np.float32) * scale, np.float32(cond.ambient), _GAMMA_LUT,
               _sensor_noise(image.size, gen), image.reshape(-1, 3))
    return image
