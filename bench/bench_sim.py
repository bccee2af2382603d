"""Rig simulator speed: camera frames per second at 1280x720 with shading and shadows (target >= 10
on 2 cores) and VLP-16 scans per second while driving (target >= 100). For context, the rate of the
primary ray cast alone (Open3D ``create_rays_pinhole`` + ``cast_rays``, no shading) is reported too, and
the rate of the two Open3D queries a frame needs, the primary cast and the occlusion test of the shadow
rays that the world's sun map leaves open (sun-facing hits near shadow edges or under pedestrians),
which bounds the frame rate from above whatever the shading costs."""

from __future__ import annotations

import time

import numpy as np
import open3d as o3d

from fusionloc.bench.common import BenchRow, check
from fusionloc.sim.camera import camera_world_rays, render_camera, sensor_noise, shade_first_pass
from fusionloc.sim.lidar import scan_lidar
from fusionloc.sim.record import default_rig
from fusionloc.sim.trajectory import loop_drive
from fusionloc.sim.world import build_world

CAMERA_TARGET_FPS = 10.0
LIDAR_TARGET_SPS = 100.0


def _rate(fn, n: int) -> float:
    """Calls per second of ``fn(i)`` over ``i = 0 .. n-1`` after one warm-up call."""
    fn(0)
    start = time.perf_counter()
    for i in range(n):
        fn(i)
    return n / (time.perf_counter() - start)


def rows(quick: bool) -> list[BenchRow]:
    world = build_world(0, "train")
    rig = default_rig((1280, 720))
    drive = loop_drive(world.length_m, 0)
    n_frames = 4 if quick else 12
    n_scans = 20 if quick else 60

    def frame(i: int) -> None:
        t = 1.0 + i / 30.0
        render_camera(world, drive.poses([t])[0] @ rig.T_base_cam, rig.camera, i, t_s=t)

    def scan(i: int) -> None:
        t = 1.0 + i / 10.0
        scan_lidar(world, lambda dt: drive.poses(t + dt) @ rig.T_base_lidar, i, t_s=t)

    fps = _rate(frame, n_frames)
    sps = _rate(scan, n_scans)

    # context: the primary ray cast alone, through Open3D's own pinhole ray generator
    scene = world.scene_at(1.0)
    T_cam_map = np.linalg.inv(drive.poses([1.0])[0] @ rig.T_base_cam)
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(rig.camera.K)), o3d.core.Tensor.from_numpy(T_cam_map),
        rig.camera.width, rig.camera.height)
    cast_fps = _rate(lambda i: scene.raycaster.cast_rays(rays), n_frames)
    primary = camera_world_rays(drive.poses([1.0])[0] @ rig.T_base_cam, rig.camera)
    hits = scene.cast(primary)
    out = np.empty((len(primary), 3), dtype=np.uint8)
    noise = sensor_noise(out.size, np.random.default_rng(0))
    shadow_rays = shade_first_pass(world, scene, primary, hits, world.condition, noise, out,
                                    np.empty(len(primary), dtype=np.uint8))[1]
    shadow = o3d.core.Tensor.from_numpy(shadow_rays)
    primary_t = o3d.core.Tensor.from_numpy(primary)
    queries_fps = _rate(lambda i: (scene.raycaster.cast_rays(primary_t), scene.raycaster.test_occlusions(shadow)),
                        n_frames)

    return [
        BenchRow("sim-camera-frames-per-s", fps, None, "frames/s (1280x720)", None, f">= {CAMERA_TARGET_FPS:g}",
                 check(fps, ">=", CAMERA_TARGET_FPS)),
        BenchRow("sim-camera-raycast-only-frames-per-s", cast_fps, None, "frames/s (1280x720)", None),
        BenchRow("sim-camera-open3d-queries-frames-per-s", queries_fps, None,
                 f"frames/s (primary + {len(shadow_rays)} open shadow rays)", None),
        BenchRow("sim-lidar-scans-per-s", sps, None, "scans/s (VLP-16)", None, f">= {LIDAR_TARGET_SPS:g}",
                 check(sps, ">=", LIDAR_TARGET_SPS)),
    ]
