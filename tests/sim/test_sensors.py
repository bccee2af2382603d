"""Rig simulator world and sensors: determinism, the board's holes, VLP-16 output, LiDAR vs camera depth,
and the Sobel + IDT edge score peaking at the true extrinsic."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import yaml

from fusionloc.calib.target import DEFAULT_TARGET
from fusionloc.calib.transforms import from_rotvec, invert, perturb, transform_error, transform_points
from fusionloc.errors import SimulationError
from fusionloc.sim.camera import camera_rays, depth_image, render_camera
from fusionloc.sim.conditions import get_condition
from fusionloc.sim.lidar import POINT_DTYPE, VLP16, scan_lidar
from fusionloc.sim.record import SWEEP_RIG_XY, default_rig, rig_from_seed
from fusionloc.sim.trajectory import static_pose, sweep_poses
from fusionloc.sim.world import build_world

SIGMA = VLP16.range_sigma_m


@pytest.fixture(scope="module")
def world():
    return build_world(3, "train", pedestrians=0)


@pytest.fixture(scope="module")
def board_setup(world):
    """A static rig facing the board 2.5 m ahead (slightly turned), plus its true placement."""
    rig = default_rig((160, 90))
    T_map_base = static_pose(*SWEEP_RIG_XY)
    placement = sweep_poses(1, 5, min_distance_m=2.5, max_distance_m=2.5)[0]
    T_map_board = T_map_base @ rig.T_base_lidar @ placement.T_lidar_board
    return rig, T_map_base, world.with_board(DEFAULT_TARGET, T_map_board), T_map_board


def xyz(points):
    return np.column_stack([points["x"], points["y"], points["z"]]).astype(np.float64)


def test_world_is_deterministic_and_seeded():
    a, b, c = build_world(7, "test1"), build_world(7, "test1"), build_world(8, "test1")
    assert [p.name for p in a.parts] == [p.name for p in b.parts]
    for pa, pb in zip(a.parts, b.parts, strict=True):
        np.testing.assert_array_equal(pa.vertices, pb.vertices)
        np.testing.assert_array_equal(pa.albedo, pb.albedo)
    assert not all(np.array_equal(pa.vertices, pc.vertices) for pa, pc in zip(a.parts, c.parts, strict=True)
                   if pa.vertices.shape == pc.vertices.shape)
    assert 2_000 < a.triangle_count < 60_000
    assert len(a.walkers) == a.condition.pedestrians


@pytest.mark.parametrize("season", ["test2", "spring"])
def test_conditions_change_foliage_but_not_buildings(season):
    summer, other = build_world(1, "train"), build_world(1, season)
    parts_s, parts_o = {p.name: p for p in summer.parts}, {p.name: p for p in other.parts}
    np.testing.assert_array_equal(parts_s["buildings"].vertices, parts_o["buildings"].vertices)
    assert not np.allclose(parts_s["trees"].albedo.mean(0), parts_o["trees"].albedo.mean(0))
    assert other.condition.foliage_density < summer.condition.foliage_density


def test_the_tuning_season_is_none_of_the_test_seasons():
    spring = get_condition("spring").to_dict()
    for name in ("train", "test1", "test2"):
        other = get_condition(name).to_dict()
        differing = {k for k in spring if k != "name" and spring[k] != other[k]}
        assert {"sun_azimuth_rad", "foliage_rgb", "foliage_density", "grass_rgb"} <= differing


def test_the_sun_of_another_hour_moves_the_light_and_nothing_else(tmp_path):
    from fusionloc.sim.record import DriveConfig, record_drive

    truths, images = [], []
    for name, sun in (("own", None), ("other", (-130.0, 38.0))):
        cfg = DriveConfig(frames=2, seed=1, world_seed=2, resolution=(64, 36), camera_hz=10.0, pedestrians=0,
                          sun_deg=sun)
        record_drive(tmp_path / name, cfg)
        truths.append((tmp_path / name / "gt.tum").read_text(encoding="utf-8"))
        lighting = DriveConfig.from_dict(cfg.to_dict()).lighting()
        rig = default_rig((64, 36))
        images.append(render_camera(build_world(2, lighting, pedestrians=0),
                                    static_pose(*SWEEP_RIG_XY) @ rig.T_base_cam, rig.camera, 0))
    assert truths[0] == truths[1]  # the same drive
    assert lighting.sun_azimuth_rad == pytest.approx(np.radians(-130.0))
    recorded = yaml.safe_load((tmp_path / "other" / "truth.yaml").read_text(encoding="utf-8"))["lighting"]
    assert recorded["sun_azimuth_rad"] == pytest.approx(np.radians(-130.0))
    assert recorded["sun_elevation_rad"] == pytest.approx(np.radians(38.0))
    assert lighting.foliage_rgb == get_condition("train").foliage_rgb
    assert np.abs(images[0].astype(int) - images[1].astype(int)).mean() > 2.0
    with pytest.raises(SimulationError, match="sun_deg"):
        DriveConfig(sun_deg=(0.0, -5.0))


def test_unknown_condition_is_named():
    with pytest.raises(SimulationError, match="condition"):
        build_world(0, "monsoon")


def test_board_has_four_real_holes(board_setup):
    _, _, world, T_map_board = board_setup
    scene = world.scene_at(0.0)
    board = DEFAULT_TARGET
    centres = board.hole_centers_board()
    solid = np.array([[0.0, 0.0, 0.0], [0.6, 0.0, 0.0], [0.0, 0.55, 0.0], [-0.35, -0.05, 0.0]])
    targets = transform_points(T_map_board, np.concatenate([centres, solid]))
    origin = transform_points(T_map_board, np.array([[0.0, 0.0, -2.0]]))[0]
    d = targets - origin
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rays = np.column_stack([np.tile(origin, (len(d), 1)), d]).astype(np.float32)
    hits = scene.cast(rays)
    dist = np.linalg.norm(targets - origin, axis=1)
    through_board = np.abs(hits.t - dist) < 0.02
    assert not through_board[:4].any(), "rays through the hole centres must not hit the board"
    assert through_board[4:].all(), "rays at the board material must hit it"


def test_vlp16_scan_fields_and_ranges(world):
    T_map_lidar = static_pose(40.0, -1.75) @ default_rig().T_base_lidar
    points = scan_lidar(world, T_map_lidar, 0)
    assert points.dtype == POINT_DTYPE
    assert 10_000 < len(points) <= 16 * 1800
    assert set(np.unique(points["ring"])) == set(range(16))
    assert points["time"].min() >= 0 and points["time"].max() < 0.1
    r = np.linalg.norm(xyz(points), axis=1)
    assert r.max() <= VLP16.max_range_m + 5 * SIGMA and r.min() >= VLP16.min_range_m - 5 * SIGMA
    # elevation of each ring within a few noise-widths of its beam angle
    el = np.degrees(np.arcsin(points["z"] / r))
    expected = np.asarray(VLP16.elevations_deg)[points["ring"]]
    assert np.abs(el - expected).max() < 0.1
    assert 0 <= points["intensity"].min() and points["intensity"].max() <= 255
    # retro-reflective lane paint is brighter than asphalt
    assert points["intensity"].max() > 100
    np.testing.assert_array_equal(points, scan_lidar(world, T_map_lidar, 0))


def _by_column(points, columns):
    col = np.floor(points["time"].astype(np.float64) * VLP16.columns * VLP16.rate_hz + 1e-3).astype(int)
    keep = np.isin(col, columns)
    return {(int(c), int(r)): p for c, r, p in zip(col[keep], points["ring"][keep], xyz(points)[keep], strict=True)}


def _median_gap(a, b):
    keys = sorted(set(a) & set(b))
    assert len(keys) > 100
    return np.median([np.linalg.norm(a[k] - b[k]) for k in keys])


def test_points_move_with_the_rig(board_setup):
    """Each column is measured from the pose at its firing time (no motion compensation): driving
    at 5 m/s towards the board ahead, the last columns see it 0.5 m closer than the first."""
    rig, T_map_base, world, _ = board_setup
    speed = 5.0

    def pose(dt):
        T = np.repeat(T_map_base[None], len(np.atleast_1d(dt)), axis=0)
        T[:, 0, 3] += speed * np.atleast_1d(dt)
        return T @ rig.T_base_lidar

    moving = scan_lidar(world, pose, 1)
    at_start = scan_lidar(world, pose(np.array([0.0]))[0], 2)
    at_end = scan_lidar(world, pose(np.array([0.0995]))[0], 3)
    first, last = np.arange(0, 60), np.arange(VLP16.columns - 60, VLP16.columns)
    assert _median_gap(_by_column(moving, first), _by_column(at_start, first)) < 3 * SIGMA
    assert _median_gap(_by_column(moving, last), _by_column(at_end, last)) < 3 * SIGMA
    assert _median_gap(_by_column(moving, last), _by_column(at_start, last)) > 0.3


def test_lidar_ranges_agree_with_camera_depth(world):
    """Points seen by the LiDAR and re-cast from the camera centre: same surface within 3 sigma."""
    rig = rig_from_seed(11, (160, 90))
    T_map_base = static_pose(60.0, -1.5, 0.05)
    points = scan_lidar(world, T_map_base @ rig.T_base_lidar, 2)
    p_cam = transform_points(rig.T_cam_lidar, xyz(points))
    uv = rig.camera.project(p_cam)
    inside = (p_cam[:, 2] > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < 160) & (uv[:, 1] >= 0) & (uv[:, 1] < 90)
    rays_cam = rig.camera.unproject(uv[inside])
    T_map_cam = T_map_base @ rig.T_base_cam
    rays = np.column_stack([np.tile(T_map_cam[:3, 3], (len(rays_cam), 1)), rays_cam @ T_map_cam[:3, :3].T])
    t_cam = world.scene_at(0.0).cast(rays.astype(np.float32)).t
    lidar_range = np.linalg.norm(p_cam[inside], axis=1)
    err = lidar_range - t_cam
    seen_by_both = np.abs(err) < 0.5          # the rest is hidden from one of the two viewpoints
    assert seen_by_both.sum() > 1000 and seen_by_both.mean() > 0.8
    assert np.mean(np.abs(err[seen_by_both]) <= 3 * SIGMA) > 0.98
    assert abs(np.std(err[seen_by_both]) - SIGMA) < 0.3 * SIGMA
    # the depth image at the nearest pixel centre agrees too, up to the pixel's footprint
    D = depth_image(world, T_map_cam, rig.camera)
    col, row = (np.floor(uv[inside][seen_by_both] + 0.5).astype(int).T)
    ok = (col < 160) & (row < 90)
    r = lidar_range[seen_by_both][ok]
    assert np.median(np.abs(D[row[ok], col[ok]] - r) / r) < 0.01


def test_render_is_seeded_and_plausible(board_setup):
    rig, T_map_base, world, _ = board_setup
    T_map_cam = T_map_base @ rig.T_base_cam
    a = render_camera(world, T_map_cam, rig.camera, 5)
    assert a.shape == (90, 160, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, render_camera(world, T_map_cam, rig.camera, 5))
    assert not np.array_equal(a, render_camera(world, T_map_cam, rig.camera, 6))
    assert 40 < a.mean() < 220 and a.std() > 20
    assert a[:10].mean(axis=(0, 1))[2] > a[:10].mean(axis=(0, 1))[0]   # blue sky at the top


def test_board_casts_a_shadow_on_the_road(board_setup):
    """Sun from the left at 70 deg: road pixels whose path to the sun crosses the board material
    (computed from the board geometry, not by the renderer) are much darker than their neighbours."""
    _, T_map_base, world, _ = board_setup
    rig = default_rig((320, 180))
    T_map_cam = T_map_base @ rig.T_base_cam
    T_map_board = T_map_cam @ from_rotvec([0.0, 0.3, 0.0], [0.5, 0.0, 6.0])
    world = world.with_board(DEFAULT_TARGET, T_map_board)
    cond = replace(world.condition, sun_azimuth_rad=np.pi / 2, sun_elevation_rad=np.radians(70.0))
    image = render_camera(world, T_map_cam, rig.camera, 0, condition=cond).astype(float).mean(axis=2).ravel()
    rays = camera_rays(rig.camera) @ T_map_cam[:3, :3].T
    depth = np.minimum(depth_image(world, T_map_cam, rig.camera).ravel(), 1e3)
    ground = T_map_cam[:3, 3] + depth[:, None] * rays
    sun = cond.sun_dir_map()
    centre, normal = T_map_board[:3, 3], T_map_board[:3, 2]
    s = (centre - ground) @ normal / (sun @ normal)
    on_plane = transform_points(invert(T_map_board), ground + s[:, None] * sun)[:, :2]
    road = (np.abs(ground[:, 2]) < 0.01) & (np.abs(ground[:, 0] - centre[0]) < 2.0) & (ground[:, 1] < 2.5)
    shadow = road & (s > 0) & DEFAULT_TARGET.contains_board_xy(np.nan_to_num(on_plane))
    lit = road & ~shadow & (s > 0) & ~DEFAULT_TARGET.contains_board_xy(np.nan_to_num(on_plane))
    lit &= np.abs(np.abs(ground[:, 1]) - 3.4) > 0.2          # not on the bright lane edge line
    assert shadow.sum() > 20 and lit.sum() > 20
    assert image[shadow].mean() < 0.7 * image[lit].mean()


def test_extrinsic_seed_stays_within_bounds():
    default = default_rig().T_cam_lidar
    for seed in range(20):
        rot_deg, trans_m = transform_error(rig_from_seed(seed).T_cam_lidar, default)
        T_lidar_cam, T_lidar_cam0 = invert(rig_from_seed(seed).T_cam_lidar), invert(default)
        assert rot_deg <= 10.0 + 1e-9
        assert np.linalg.norm(T_lidar_cam[:3, 3] - T_lidar_cam0[:3, 3]) <= 0.2 + 1e-9
        assert trans_m > 0
    # default rig: camera in front of and above the LiDAR, looking forward
    T_lidar_cam = invert(default)
    assert T_lidar_cam[0, 3] > 0 and T_lidar_cam[2, 3] > 0
    np.testing.assert_allclose(T_lidar_cam[:3, 2], [1.0, 0.0, 0.0], atol=1e-12)


def test_edge_score_peaks_at_the_true_extrinsic(world):
    """Sobel + IDT score (Velas eq. 3, 4) over four static board poses: the true extrinsic is a
    local maximum over +-0.5 deg / +-5 cm perturbations of each axis."""
    from fusionloc.calib.edge_score import EdgeScorer, make_edge_frame
    from fusionloc.calib.edges import edge_distance_image
    from fusionloc.calib.lidar_edges import scan_edges

    rig = default_rig((640, 360))
    T_map_base = static_pose(*SWEEP_RIG_XY)
    frames = []
    for placement in sweep_poses(4, 5):
        scene = world.with_board(DEFAULT_TARGET, T_map_base @ rig.T_base_lidar @ placement.T_lidar_board)
        image = render_camera(scene, T_map_base @ rig.T_base_cam, rig.camera, 0)
        points = scan_lidar(scene, T_map_base @ rig.T_base_lidar, 0)
        weights = scan_edges(xyz(points), points["ring"])
        frames.append(make_edge_frame(xyz(points), weights, edge_distance_image(image), rig.camera, min_weight=0.3))
    scorer = EdgeScorer(frames, rig.camera)
    best = scorer.score(rig.T_cam_lidar)
    for axis in range(6):
        for sign in (-1.0, 1.0):
            rot, trans = np.zeros(3), np.zeros(3)
            if axis < 3:
                rot[axis] = sign * np.radians(0.5)
            else:
                trans[axis - 3] = sign * 0.05
            assert scorer.score(perturb(rig.T_cam_lidar, rot, trans)) < best, (axis, sign)
