"""Compiled loops of the rig simulator against plain numpy references: box culling, value noise and
textures, the static + dynamic scene against one merged scene, the fused camera shading, and the sun
map's shadows against exact shadow rays."""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit

from fusionloc.calib.target import DEFAULT_TARGET
from fusionloc.sim import camera as sim_camera
from fusionloc.sim.kernels import (
    NOISE_TABLE_SIZE,
    PAINT_ALBEDO,
    SUN_SHADOW,
    SUN_UNKNOWN,
    TEX_ASPHALT,
    TEX_GRASS,
    TEX_PAVING,
    lane_marking,
    rays_into_boxes,
    sun_lookup,
    textured_albedo,
    value_noise,
)
from fusionloc.sim.record import default_rig
from fusionloc.sim.scene import NOISE_TABLES, MeshBuilder, Scene
from fusionloc.sim.sunmap import build_sun_map
from fusionloc.sim.trajectory import static_pose
from fusionloc.sim.world import build_world


@pytest.fixture(scope="module")
def crowded():
    """A world with many pedestrians and a board: plenty of dynamic geometry in view."""
    world = build_world(2, "test1", pedestrians=40, length_m=60.0)
    T_map_board = static_pose(20.0, 1.0)
    T_map_board[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # faces -x
    T_map_board[2, 3] = 1.5
    return world.with_board(DEFAULT_TARGET, T_map_board)


def _slab_reference(rays, t_max, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / rays[:, None, 3:].astype(np.float64)
        a = (lo[None] - rays[:, None, :3]) * inv
        b = (hi[None] - rays[:, None, :3]) * inv
    t0 = np.maximum(np.minimum(a, b).max(axis=2), 0.0)
    t1 = np.minimum(np.maximum(a, b).min(axis=2), t_max[:, None])
    return (t0 <= t1).any(axis=1)


def test_rays_into_boxes_matches_slab_reference():
    rng = np.random.default_rng(0)
    n = 4000
    rays = np.empty((n, 6), dtype=np.float32)
    rays[:, :3] = rng.uniform(-5, 5, (n, 3))
    rays[:, 3:] = rng.normal(size=(n, 3))
    rays[:500, 3] = 0.0                       # directions parallel to a slab
    rays[500:800, 4:] = 0.0
    lo = rng.uniform(-3, 2, (3, 3)).astype(np.float32)
    hi = lo + rng.uniform(0.2, 2.0, (3, 3)).astype(np.float32)
    aim = (lo[1] + hi[1]) / 2 + rng.normal(0.0, 0.5, (n // 2, 3)) - rays[1000:1000 + n // 2, :3]
    rays[1000:1000 + n // 2, 3:] = aim / np.linalg.norm(aim, axis=1, keepdims=True)
    t_max = rng.uniform(0.0, 6.0, n).astype(np.float32)
    t_max[::5] = np.inf
    got = rays_into_boxes(rays, t_max, lo, hi)
    want = _slab_reference(rays, t_max, lo, hi)
    assert want.sum() > 300 and (~want).sum() > 300
    np.testing.assert_array_equal(got, want)


def _bilinear_reference(x, y, cell_m, table):
    gx, gy = x / cell_m, y / cell_m
    c0, r0 = np.floor(gx).astype(int), np.floor(gy).astype(int)
    ax, ay = gx - c0, gy - r0
    m = NOISE_TABLE_SIZE
    v = lambda r, c: table[r % m, c % m]  # noqa: E731
    return ((1 - ay) * ((1 - ax) * v(r0, c0) + ax * v(r0, c0 + 1))
            + ay * ((1 - ax) * v(r0 + 1, c0) + ax * v(r0 + 1, c0 + 1)))


def test_value_noise_is_bilinear_and_wraps():
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-300, 300, 500), rng.uniform(-300, 300, 500)
    table = NOISE_TABLES[2]
    got = np.array([value_noise(a, b, 1 / 0.15, table) for a, b in zip(x, y, strict=True)])
    np.testing.assert_allclose(got, _bilinear_reference(x, y, 0.15, table), atol=2e-4)
    assert 0.0 <= got.min() and got.max() < 1.0
    period = NOISE_TABLE_SIZE * 0.15
    assert value_noise(1.234, 5.678, 1 / 0.15, table) == pytest.approx(
        value_noise(1.234 + period, 5.678 - period, 1 / 0.15, table), abs=1e-4)


def test_textures_paint_joints_and_grass():
    albedo = np.array([[0.2, 0.2, 0.2], [0.5, 0.5, 0.5], [0.3, 0.6, 0.1]], dtype=np.float32)
    texture = np.array([TEX_ASPHALT, TEX_PAVING, TEX_GRASS], dtype=np.uint8)
    points = np.array([[1.0, 0.0, 0.0],        # dashed centre line (x mod 6 < 3)
                       [4.0, 0.0, 0.0],        # gap between dashes
                       [1.0, 3.4, 0.0],        # solid edge line
                       [0.0, 0.1, 0.12],       # paving joint at x = 0 (0.5 m slabs)
                       [0.25, 0.25, 0.12]],    # slab centre
                      dtype=np.float32)
    tri = np.array([0, 0, 0, 1, 1])
    out = textured_albedo(tri, points, albedo, texture, NOISE_TABLES)
    np.testing.assert_allclose(out[0], PAINT_ALBEDO)
    np.testing.assert_allclose(out[2], PAINT_ALBEDO)
    assert lane_marking(1.0, 0.0) and not lane_marking(4.0, 0.0)
    assert 0.85 * 0.2 <= out[1, 0] <= 1.15 * 0.2
    np.testing.assert_allclose(out[3], 0.55 * 0.5, rtol=1e-6)
    assert 0.9 * 0.5 <= out[4, 0] <= 1.1 * 0.5
    rng = np.random.default_rng(2)
    grass_points = rng.uniform(-50, 50, (2000, 3)).astype(np.float32)
    grass = textured_albedo(np.full(2000, 2), grass_points, albedo, texture, NOISE_TABLES)
    factor = grass[:, 1] / albedo[2, 1]
    assert 0.7 <= factor.min() and factor.max() <= 1.4 and factor.std() > 0.05
    np.testing.assert_allclose(grass / albedo[2], factor[:, None] * np.ones(3), rtol=1e-5)


def test_static_and_dynamic_layers_match_one_merged_scene(crowded):
    rig = default_rig((320, 180))
    merged_world = crowded
    split = merged_world.scene_at(3.0)
    merged = Scene(list(merged_world.parts) + merged_world.dynamic_parts(3.0))
    assert split.dynamic is not None and split.static.end == merged_world.triangle_count
    for x in (5.0, 12.0, 30.0):
        T_map_cam = static_pose(x, -1.75) @ rig.T_base_cam
        rays = sim_camera.camera_world_rays(T_map_cam, rig.camera)
        a, b = split.cast(rays), merged.cast(rays)
        candidates = sim_camera.dynamic_candidates(split, T_map_cam, rig.camera)
        assert candidates is not None and 0 < len(candidates) < len(rays)
        c = split.cast(rays, candidates)
        np.testing.assert_array_equal(a.t, c.t)
        np.testing.assert_array_equal(a.tri, c.tri)
        np.testing.assert_array_equal(a.t, b.t)
        same = a.tri == b.tri
        assert same.mean() > 0.995
        # where the triangle differs the ray hit an edge shared at the same distance
        np.testing.assert_array_equal(a.tri >= 0, b.tri >= 0)
        sun = np.array([0.4, 0.3, 0.8], dtype=np.float32) / np.linalg.norm([0.4, 0.3, 0.8])
        shadow = rays.copy()
        shadow[:, :3] += np.where(np.isfinite(a.t), a.t, 0.0)[:, None] * rays[:, 3:] + 2e-3 * a.normal
        shadow[:, 3:] = sun
        np.testing.assert_array_equal(split.occluded(shadow), merged.occluded(shadow))
    dynamic_hits = (a.tri >= split.static.end).sum()
    assert dynamic_hits > 0


def test_board_worlds_share_the_static_layer(crowded):
    other = crowded.with_board(DEFAULT_TARGET, static_pose(40.0, 1.0))
    assert other.scene_at(0.0).static is crowded.scene_at(0.0).static


def _reference_render(world, T_map_cam, camera, seed):
    """The shading equation in numpy on the scene's own casts (Lambert + ambient, shadows, sky, gamma, noise)."""
    cond = world.condition
    scene = world.scene_at(0.0)
    rays = sim_camera.camera_world_rays(T_map_cam, camera)
    hits = scene.cast(rays)
    hit = hits.tri >= 0
    points = rays[:, :3] + np.where(hit, hits.t, 0.0)[:, None] * rays[:, 3:]
    albedo = scene.albedo_at(np.where(hit, hits.tri, 0), points.astype(np.float32)).astype(np.float64)
    sun = cond.sun_dir_map()
    cos_sun = np.maximum(hits.normal @ sun, 0.0) * hit
    shadow = np.column_stack([points + 2e-3 * hits.normal, np.broadcast_to(sun, points.shape)]).astype(np.float32)
    lit = cos_sun * ~scene.occluded(shadow)
    scale = cond.exposure * (sim_camera.GAMMA_LUT_SIZE - 1)
    sun_rgb, horizon, zenith = (np.asarray(c) * scale
                                for c in (cond.sun_rgb, cond.sky_horizon_rgb, cond.sky_zenith_rgb))
    radiance = albedo * (lit[:, None] * sun_rgb + (cond.ambient * (0.6 + 0.4 * hits.normal[:, 2]))[:, None] * horizon)
    d = rays[:, 3:].astype(np.float64)
    up = np.clip(d[:, 2], 0, 1)[:, None] ** 0.6
    glow = np.clip(d @ sun, 0, 1)[:, None] ** 64
    sky = (1 - up) * horizon + up * zenith + glow * sun_rgb
    radiance = np.where(hit[:, None], radiance, sky)
    value = sim_camera.GAMMA_LUT[np.minimum(radiance, sim_camera.GAMMA_LUT_SIZE - 1).astype(int)]
    value = value + sim_camera.sensor_noise(value.size, np.random.default_rng(seed)).reshape(value.shape)
    return np.clip(value, 0, 255).astype(np.uint8).reshape(camera.height, camera.width, 3)


def test_fused_shading_matches_numpy_reference():
    world = build_world(4, "test1", pedestrians=0, length_m=60.0)
    rig = default_rig((200, 120))
    T_map_cam = static_pose(15.0, 1.75, 0.4) @ rig.T_base_cam
    got = sim_camera.render_camera(world, T_map_cam, rig.camera, 9)
    want = _reference_render(world, T_map_cam, rig.camera, 9)
    diff = np.abs(got.astype(int) - want)
    assert diff.max() <= 1 and (diff > 0).mean() < 0.01


@njit
def _lookups(points_sun, sun_map):
    out = np.empty(len(points_sun), dtype=np.int64)
    for i in range(len(points_sun)):
        out[i] = sun_lookup(points_sun[i, 0], points_sun[i, 1], points_sun[i, 2], sun_map[0], sun_map[1], sun_map[2],
                            sun_map[3], sun_map[4])
    return out


def test_sun_map_decisions_match_exact_shadow_rays():
    """Random boxes and tilted plates: wherever the sun map decides, its answer equals Open3D's shadow ray."""
    rng = np.random.default_rng(5)
    mb = MeshBuilder()
    mb.quad([(-10, -10, 0), (10, -10, 0), (10, 10, 0), (-10, 10, 0)], (0.5, 0.5, 0.5), 0.3)
    for _ in range(40):
        lo = rng.uniform([-8, -8, 0], [6, 6, 2])
        mb.box(lo, lo + rng.uniform(0.05, 2.5, 3), (0.5, 0.5, 0.5), 0.3)
    for _ in range(4):
        mb.oriented_box(rng.uniform([-8, -8, 1], [8, 8, 3]), (2.0, 0.03, 1.5), rng.uniform(0, np.pi), (0.5,) * 3, 0.3)
    part = mb.part("blocks")
    sun = np.array([0.5, -0.3, 0.8]) / np.linalg.norm([0.5, -0.3, 0.8])
    sun_map = build_sun_map([part], sun, np.array([-10.0, -10.0, -0.1]), np.array([10.0, 10.0, 5.0]))
    points = np.concatenate([rng.uniform([-9, -9, 0.002], [9, 9, 0.002], (20000, 3)),
                             rng.uniform([-9, -9, 0.0], [9, 9, 4.0], (20000, 3))])
    state = _lookups(points @ sun_map.basis.T, (sun_map.a0, sun_map.b0, 1.0 / sun_map.texel_m, sun_map.texels,
                                               sun_map.plane))
    rays = np.column_stack([points, np.broadcast_to(sun, points.shape)]).astype(np.float32)
    exact = Scene([part]).occluded(rays)
    decided = state != SUN_UNKNOWN
    assert decided.mean() > 0.8 and exact[decided].mean() > 0.15
    np.testing.assert_array_equal(exact[decided], state[decided] == SUN_SHADOW)
    # some decisions come from texels that no triangle covers but a plane bounds from above
    ab = (points @ sun_map.basis.T)[:, :2]
    col, row = ((ab - [sun_map.a0, sun_map.b0]) / sun_map.texel_m).astype(int).T
    code = sun_map.texels[row.clip(0, sun_map.texels.shape[0] - 1), col.clip(0, sun_map.texels.shape[1] - 1), 1]
    assert (decided & (code <= -2)).sum() > 100


@pytest.mark.parametrize("condition", ["train", "test1", "test2"])
def test_sun_map_shadows_equal_exact_shadow_rays(crowded, condition):
    """A rendered frame's sun visibility (sun map + pending shadow rays, pedestrians and board included)
    against an exact shadow ray for every sun-facing pixel."""
    world = build_world(2, condition, pedestrians=40, length_m=60.0).with_board(crowded.board, crowded.T_map_board)
    rig = default_rig((320, 180))
    for x in (5.0, 20.0):
        t_s = 3.0
        T_map_cam = static_pose(x, -1.75) @ rig.T_base_cam
        _, sunlit = sim_camera.render_frame(world, T_map_cam, rig.camera, 0, t_s=t_s)
        scene = world.scene_at(t_s)
        rays = sim_camera.camera_world_rays(T_map_cam, rig.camera)
        hits = scene.cast(rays)
        sun = world.condition.sun_dir_map()
        facing = (hits.tri >= 0) & (hits.normal @ sun > 0)
        points = rays[:, :3] + np.where(facing, hits.t, 0.0)[:, None] * rays[:, 3:]
        shadow = np.column_stack([points + sim_camera.SHADOW_OFFSET_M * hits.normal,
                                  np.broadcast_to(sun, points.shape)]).astype(np.float32)
        exact = facing & ~scene.occluded(shadow)
        assert facing.sum() > 5000 and 0.05 < (facing & ~exact).sum() / facing.sum()
        assert np.mean(sunlit.ravel() == exact) >= 0.999
