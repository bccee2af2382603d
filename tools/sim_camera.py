"""Ray-cast camera of the rig simulator.

API: ``render_camera(world, T_map_cam, camera, rng, *, t_s=0.0, condition=None) -> (H,W,3) uint8 RGB``.
One ray per pixel centre through ``camera.unproject`` (so plumb_bob distortion is exact; rays are
cached per camera), first hits from ``Scene.cast``, Lambert shading under the condition's sun with
cast shadows (from the world's exact sun map where it decides, exact shadow rays for the sun-facing
pixels it leaves open and under pedestrians and the board), hemispherical ambient light, a sky
gradient with a sun glow for misses, exposure, sRGB gamma and Gaussian sensor noise (a window of
a fixed bank of normal draws at an offset drawn from ``rng``). ``depth_image(world, T_map_cam,
camera)`` returns the ray-cast Euclidean range (H,W) in metres (inf = sky), the camera's view of
the same surfaces the LiDAR measures. ``render_frame`` also returns where the sun is visible.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.transforms import check_shape, validate_transform
from fusionloc.rng import RngLike, as_generator
from fusionloc.tools.sim_kernels import camera_pass, shade_pending, world_rays
from fusionloc.tools.sim_world import NOISE_TABLES, Condition, Hits, Scene, World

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


def _light(cond: Condition) -> tuple[NDArray[np.float32], ...]:
    """Sun direction (3,) and sun, horizon and zenith radiance (3,) in gamma lookup-table steps (exposure)."""
    scale = np.float32(cond.exposure * (GAMMA_LUT_SIZE - 1))
    return (cond.sun_dir_map().astype(np.float32), *(np.asarray(c, dtype=np.float32) * scale for c in
                                                     (cond.sun_rgb, cond.sky_horizon_rgb, cond.sky_zenith_rgb)))


def _shade_first_pass(world: World, scene: Scene, rays: NDArray[np.float32], hits: Hits, cond: Condition,
                      noise: NDArray[np.float32], out: NDArray[np.uint8], sunlit: NDArray[np.uint8]
                      ) -> tuple[NDArray[Any], ...]:
    """``camera_pass`` with the world's sun map: shades ``out`` (N,3) except the pending sun-facing pixels,
    returned as (indices (K,), shadow rays (K,6), albedo (K,3), n.s (K,))."""
    sun_map = world.sun_map(cond.sun_dir_map())
    boxes = sun_map.boxes(scene.dynamic.lo, scene.dynamic.hi) if scene.dynamic is not None else np.zeros((0, 5))
    sun, sun_rgb, horizon, zenith = _light(cond)
    return camera_pass(rays, hits.t, hits.tri, hits.normal, scene.albedo, scene.texture, NOISE_TABLES, sun,
                       SHADOW_OFFSET_M, sun_map.basis, sun_map.a0, sun_map.b0, 1.0 / sun_map.texel_m, sun_map.top,
                       sun_map.bound, sun_map.plane, boxes, sun_rgb, horizon, zenith, np.float32(cond.ambient),
                       _GAMMA_LUT, noise, out, sunlit)


def render_frame(world: World, T_map_cam: NDArray[np.float64], camera: CameraModel, rng: RngLike = None,
                 *, t_s: float = 0.0, condition: Condition | None = None
                 ) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """The image (H,W,3) uint8 RGB seen by ``camera`` at pose ``T_map_cam`` at time ``t_s``, and the
    pixels (H,W) bool whose surface faces the sun and sees it."""
    cond = world.condition if condition is None else condition
    gen = as_generator(rng)
    scene = world.scene_at(t_s)
    rays = _world_rays(T_map_cam, camera)
    hits = scene.cast(rays)
    image = np.empty((camera.height, camera.width, 3), dtype=np.uint8)
    out = image.reshape(-1, 3)
    noise = _sensor_noise(image.size, gen)
    sunlit = np.empty(len(rays), dtype=np.uint8)
    pending, shadow, albedo, cos_sun = _shade_first_pass(world, scene, rays, hits, cond, noise, out, sunlit)
    _, sun_rgb, horizon, _ = _light(cond)
    shade_pending(pending, albedo, cos_sun, scene.occluded(shadow), hits.normal, sun_rgb, horizon,
                  np.float32(cond.ambient), _GAMMA_LUT, noise, out, sunlit)
    return image, sunlit.view(np.bool_).reshape(camera.height, camera.width)


def render_camera(world: World, T_map_cam: NDArray[np.float64], camera: CameraModel, rng: RngLike = None,
                  *, t_s: float = 0.0, condition: Condition | None = None) -> NDArray[np.uint8]:
    """Render the image (H,W,3) uint8 RGB seen by ``camera`` at pose ``T_map_cam`` at time ``t_s``."""
    return render_frame(world, T_map_cam, camera, rng, t_s=t_s, condition=condition)[0]
