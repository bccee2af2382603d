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

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.transforms import check_shape, invert, transform_points, validate_transform
from fusionloc.rng import RngLike, as_generator
from fusionloc.sim.conditions import Condition
from fusionloc.sim.kernels import camera_pass, pixels_in_rects, shade_pending, world_rays
from fusionloc.sim.scene import NOISE_TABLES, Hits, Scene, box_corners
from fusionloc.sim.world import World

SHADOW_OFFSET_M = 2e-3
NOISE_DN = 1.5              # sensor noise, standard deviation in 8-bit counts
_VIEW_CACHE: dict[bytes, _CameraView] = {}
_VIEW_CACHE_SIZE = 4


@dataclass(frozen=True)
class _CameraView:
    """Unit rays (H*W,3) of a camera and, where every ray points forward, their normalised image
    coordinates (H,W,2) (x/z, y/z) with the lowest and highest y of each row (H,)."""

    rays: NDArray[np.float32]
    image_xy: NDArray[np.float32] | None
    row_lo: NDArray[np.float32] | None
    row_hi: NDArray[np.float32] | None


def _camera_view(camera: CameraModel) -> _CameraView:
    key = repr((camera.model, camera.width, camera.height)).encode() + camera.K.tobytes() + camera.distortion.tobytes()
    view = _VIEW_CACHE.get(key)
    if view is None:
        u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
        rays = camera.unproject(np.column_stack([u.ravel(), v.ravel()])).astype(np.float32)
        view = _CameraView(rays, None, None, None)
        if rays[:, 2].min() > FORWARD_MIN:
            xy = (rays[:, :2] / rays[:, 2:]).reshape(camera.height, camera.width, 2)
            view = _CameraView(rays, xy, xy[..., 1].min(axis=1), xy[..., 1].max(axis=1))
        if len(_VIEW_CACHE) >= _VIEW_CACHE_SIZE:
            _VIEW_CACHE.pop(next(iter(_VIEW_CACHE)))
        _VIEW_CACHE[key] = view
    return view


FORWARD_MIN = 1e-6          # camera-frame z of a ray or box corner counted as in front of the camera
RECT_SLACK = 1e-5           # widening of the boxes' image rectangles, for float32 rounding


def camera_rays(camera: CameraModel) -> NDArray[np.float32]:
    """Unit rays (H*W,3) float32 through every pixel centre, row-major; cached per camera."""
    return _camera_view(camera).rays


def camera_world_rays(T_map_cam: NDArray[np.float64], camera: CameraModel, span: slice = slice(None)
                ) -> NDArray[np.float32]:
    """Rays (N,6) ``[origin, direction]`` in the map frame through every pixel centre (of ``span``)."""
    T = validate_transform(check_shape(T_map_cam, (4, 4), "T_map_cam"), "T_map_cam")
    return world_rays(camera_rays(camera)[span], T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32))


def dynamic_candidates(scene: Scene, T_map_cam: NDArray[np.float64], camera: CameraModel
                        ) -> NDArray[np.int64] | None:
    """Pixels whose ray may enter a dynamic object's box: inside the bounding rectangle, in normalised
    image coordinates, of each box in front of the camera (none for boxes behind it). None (every
    pixel) when a box crosses the camera plane or the camera sees backwards."""
    view = _camera_view(camera)
    if scene.dynamic is None or view.image_xy is None or view.row_lo is None or view.row_hi is None:
        return None
    corners_cam = transform_points(invert(T_map_cam), box_corners(scene.dynamic.lo, scene.dynamic.hi).reshape(-1, 3))
    corners_cam = corners_cam.reshape(-1, 8, 3)
    z = corners_cam[..., 2]
    if np.any((z.min(axis=1) <= FORWARD_MIN) & (z.max(axis=1) > 0.0)):
        return None
    ahead = corners_cam[z.min(axis=1) > FORWARD_MIN]
    xy = ahead[..., :2] / ahead[..., 2:]
    rects = np.column_stack([xy[..., 0].min(1) - RECT_SLACK, xy[..., 0].max(1) + RECT_SLACK,
                             xy[..., 1].min(1) - RECT_SLACK, xy[..., 1].max(1) + RECT_SLACK]).reshape(-1, 4)
    return pixels_in_rects(view.image_xy, view.row_lo, view.row_hi, rects)


def depth_image(world: World, T_map_cam: NDArray[np.float64], camera: CameraModel,
                t_s: float = 0.0) -> NDArray[np.float32]:
    """Ray-cast Euclidean range (H,W) float32 in metres from the camera centre; inf where nothing is hit."""
    scene = world.scene_at(t_s)
    hits = scene.cast(camera_world_rays(T_map_cam, camera), dynamic_candidates(scene, T_map_cam, camera))
    return hits.t.reshape(camera.height, camera.width)


def _gamma_lut() -> NDArray[np.float32]:
    """8-bit values of linear intensities 0..1 in 4096 steps (sRGB-like gamma 1/2.2)."""
    return (np.linspace(0.0, 1.0, GAMMA_LUT_SIZE) ** (1 / 2.2) * 255.0 + 0.5).astype(np.float32)


GAMMA_LUT_SIZE = 4096
GAMMA_LUT = _gamma_lut()


NOISE_BANK_SLACK = 1 << 16
_NOISE_BANKS: dict[int, NDArray[np.float32]] = {}


def sensor_noise(n: int, rng: np.random.Generator) -> NDArray[np.float32]:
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


def shade_first_pass(world: World, scene: Scene, rays: NDArray[np.float32], hits: Hits, cond: Condition,
                      noise: NDArray[np.float32], out: NDArray[np.uint8], sunlit: NDArray[np.uint8],
                      entering: threading.Event | None = None) -> tuple[NDArray[Any], ...]:
    """``camera_pass`` with the world's sun map: shades ``out`` (N,3) except the pending sun-facing pixels,
    returned as (indices (K,), shadow rays (K,6), albedo (K,3), n.s (K,)). ``entering`` is set just
    before the compiled pass, which releases the GIL once it has read its arguments."""
    sun_map = world.sun_map(cond.sun_dir_map())
    boxes = sun_map.boxes(scene.dynamic.lo, scene.dynamic.hi) if scene.dynamic is not None else np.zeros((0, 5))
    sun, sun_rgb, horizon, zenith = _light(cond)
    if entering is not None:
        entering.set()
    return camera_pass(rays, hits.t, hits.tri, hits.normal, scene.albedo, scene.texture, NOISE_TABLES, sun,
                       SHADOW_OFFSET_M, sun_map.basis, sun_map.a0, sun_map.b0, 1.0 / sun_map.texel_m,
                       sun_map.texels, sun_map.plane, boxes, sun_rgb, horizon, zenith, np.float32(cond.ambient),
                       GAMMA_LUT, noise, out, sunlit)


def _span_candidates(candidates: NDArray[np.int64] | None, span: slice) -> NDArray[np.int64] | None:
    """The increasing pixel indices ``candidates`` that fall in ``span``, relative to its start."""
    if candidates is None:
        return None
    lo, hi = np.searchsorted(candidates, [span.start, span.stop])
    return candidates[lo:hi] - span.start


def _worker() -> ThreadPoolExecutor:
    """The shading thread of this process (a forked child gets its own)."""
    pid = os.getpid()
    if pid not in _WORKERS:
        _WORKERS.clear()
        _WORKERS[pid] = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim-camera")
    return _WORKERS[pid]


CAMERA_SPANS = 4            # pixel spans of a frame: shading one overlaps the ray casts of the next
_WORKERS: dict[int, ThreadPoolExecutor] = {}


def render_frame(world: World, T_map_cam: NDArray[np.float64], camera: CameraModel, rng: RngLike = None,
                 *, t_s: float = 0.0, condition: Condition | None = None
                 ) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """The image (H,W,3) uint8 RGB seen by ``camera`` at pose ``T_map_cam`` at time ``t_s``, and the
    pixels (H,W) bool whose surface faces the sun and sees it.

    The frame is cast in CAMERA_SPANS spans of pixels; a worker thread shades each span (compiled,
    without the GIL) while Open3D casts the next one and tests the open shadow rays of the previous.
    """
    cond = world.condition if condition is None else condition
    gen = as_generator(rng)
    scene = world.scene_at(t_s)
    world.sun_map(cond.sun_dir_map())          # built here, not on the worker
    candidates = dynamic_candidates(scene, T_map_cam, camera)
    image = np.empty((camera.height, camera.width, 3), dtype=np.uint8)
    out = image.reshape(-1, 3)
    noise = sensor_noise(image.size, gen)
    n = len(out)
    sunlit = np.empty(n, dtype=np.uint8)
    _, sun_rgb, horizon, _ = _light(cond)
    spans = [slice(n * j // CAMERA_SPANS, n * (j + 1) // CAMERA_SPANS) for j in range(CAMERA_SPANS)]
    jobs = []
    entering = None
    for span in spans:
        rays = camera_world_rays(T_map_cam, camera, span)
        if entering is not None:
            # Open3D keeps the GIL while it casts: let the shading thread into its compiled pass first
            entering.wait()
        hits = scene.cast(rays, _span_candidates(candidates, span))
        entering = threading.Event()
        jobs.append((hits, _worker().submit(shade_first_pass, world, scene, rays, hits, cond,
                                            noise[3 * span.start:3 * span.stop], out[span], sunlit[span],
                                            entering)))
    for span, (hits, job) in zip(spans, jobs, strict=True):
        pending, shadow, albedo, cos_sun = job.result()
        shade_pending(pending, albedo, cos_sun, scene.occluded(shadow), hits.normal, sun_rgb, horizon,
                      np.float32(cond.ambient), GAMMA_LUT, noise[3 * span.start:3 * span.stop], out[span],
                      sunlit[span])
    return image, sunlit.view(np.bool_).reshape(camera.height, camera.width)


def render_camera(world: World, T_map_cam: NDArray[np.float64], camera: CameraModel, rng: RngLike = None,
                  *, t_s: float = 0.0, condition: Condition | None = None) -> NDArray[np.uint8]:
    """Render the image (H,W,3) uint8 RGB seen by ``camera`` at pose ``T_map_cam`` at time ``t_s``."""
    return render_frame(world, T_map_cam, camera, rng, t_s=t_s, condition=condition)[0]
