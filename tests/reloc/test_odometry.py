"""LiDAR odometry and the particle filter driven by it, on synthetic ground truth: the recovered
frame-to-frame motion, deskewing of sweeps off the frame stamps, the gates, and the filter with a
CNN whose errors persist for seconds, through a U-turn."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from fusionloc.calib.transforms import from_rotvec, invert, transform_error
from fusionloc.errors import FilterError, InputError
from fusionloc.reloc.evaluate import evaluate_sequence, odometry_filter
from fusionloc.reloc.map_synthetic import (
    R_WORLD_CAM,
    STEP_NS,
    box_road,
    drive,
    relative_motions,
    scans_at,
    u_turn_drive,
)
from fusionloc.reloc.odometry import OdometryConfig, ScanOdometry, scan_odometry
from fusionloc.reloc.particle_filter import FilterConfig, ParticleFilter

SCAN_POINTS = 10_000  # a random sample of the surfaces in range: a VLP-16 sees about 20 000 points


@pytest.fixture(scope="module")
def road() -> tuple[np.ndarray, cKDTree]:
    points = box_road(np.random.default_rng(0))
    return points, cKDTree(points)


def motion_errors(estimated: np.ndarray, T_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rotation deg, translation m) of each estimated motion (N,4,4; row 0 unused) against the truth."""
    pairs = [transform_error(est, true) for est, true in zip(estimated[1:], relative_motions(T_true)[1:], strict=True)]
    rot, trans = zip(*pairs, strict=True)
    return np.asarray(rot), np.asarray(trans)


def test_odometry_recovers_the_motion_between_scans(road: tuple[np.ndarray, cKDTree]) -> None:
    T_true = drive(30)
    scans = scans_at(*road, T_true, np.random.default_rng(1), points=SCAN_POINTS)
    stamps = np.arange(30, dtype=np.int64) * STEP_NS
    motions = scan_odometry(scans, stamps)
    assert np.isnan(motions[0]).all()  # no previous scan
    rot_deg, trans_m = motion_errors(motions, T_true)
    assert np.median(trans_m) < 0.02 and trans_m.max() < 0.05  # per 0.5 m step
    assert np.median(rot_deg) < 0.06 and rot_deg.max() < 0.2


def test_odometry_gives_the_same_motions_every_time(road: tuple[np.ndarray, cKDTree]) -> None:
    """Bit for bit, so that an evaluation that uses the odometry can be repeated (Open3D's
    registration_icp gave motions up to 4 cm apart on the same two scans)."""
    T_true = drive(12)
    scans = scans_at(*road, T_true, np.random.default_rng(4), points=SCAN_POINTS)
    stamps = np.arange(12, dtype=np.int64) * STEP_NS
    first, second = scan_odometry(scans, stamps), scan_odometry(scans, stamps)
    assert np.isfinite(first[1:]).all()
    assert np.array_equal(first, second, equal_nan=True)


def skewed_scans(road: tuple[np.ndarray, cKDTree], T_true: np.ndarray, offsets_s: np.ndarray,
                 rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """Scans measured over a 0.1 s sweep that starts ``offsets_s`` after each frame's stamp: each point
    is seen from the pose at its own time (the drive's 5 m/s along the camera's z), in that pose's frame."""
    out = []
    for T, offset in zip(T_true, offsets_s, strict=True):
        points_cam, _ = scans_at(*road, T[None], rng, points=SCAN_POINTS)[0]
        times = offset + rng.uniform(0.0, 0.1, len(points_cam))
        # the camera at time τ is 5 τ m further along its z: a point there reads 5 τ m nearer
        out.append((points_cam - np.outer(times, [0.0, 0.0, 5.0]), times))
    return out


def test_odometry_deskews_sweeps_that_start_off_the_stamp(road: tuple[np.ndarray, cKDTree]) -> None:
    T_true = drive(30)
    for T in T_true:  # straight along x at 5 m/s, so that the skew is a pure translation
        T[:3, :3] = R_WORLD_CAM
        T[1, 3] = 0.0
    offsets = np.random.default_rng(2).uniform(-0.05, 0.05, len(T_true))
    scans = skewed_scans(road, T_true, offsets, np.random.default_rng(3))
    stamps = np.arange(30, dtype=np.int64) * STEP_NS
    _, deskewed = motion_errors(scan_odometry(scans, stamps), T_true)
    _, raw = motion_errors(scan_odometry([(p, None) for p, _ in scans], stamps), T_true)
    assert np.median(raw) > 0.1  # the sweeps' offsets, up to ±0.25 m at 5 m/s
    assert np.median(deskewed) < 0.03


def test_odometry_registers_a_turn_beyond_its_guess(road: tuple[np.ndarray, cKDTree]) -> None:
    """A frame that turns 50° about the vertical after a straight drive, in scans of the boxes alone (no
    ground to hold a wrong alignment): ICP from the guess (no turn) fails the fitness gate, and the
    yaw hypotheses register it."""
    T_true = drive(3)
    for T in T_true:
        T[:3, :3] = R_WORLD_CAM
    T_true[2, :3, :3] = from_rotvec([0.0, 0.0, np.radians(50.0)])[:3, :3] @ R_WORLD_CAM
    scans = [(p[p[:, 1] < 1.8], None) for p, _ in scans_at(*road, T_true, np.random.default_rng(7),
                                                            points=SCAN_POINTS)]  # camera 1.9 m up, y down
    stamps = np.arange(3, dtype=np.int64) * 10 * STEP_NS  # 1 s apart: 50°/s, within the turn-rate gate
    rot_deg, trans_m = motion_errors(scan_odometry(scans, stamps), T_true)
    assert rot_deg[1] < 0.5 and trans_m[1] < 0.05
    assert np.isnan(scan_odometry(scans, stamps, OdometryConfig(yaw_hypotheses_deg=()))[2]).all()


def test_odometry_refuses_what_it_cannot_register(road: tuple[np.ndarray, cKDTree]) -> None:
    T_true = drive(3)
    scans = scans_at(*road, T_true, np.random.default_rng(4))
    odometry = ScanOdometry()
    assert odometry.step(scans[0], 0) is None
    far = invert(from_rotvec([0.0, 0.0, 0.0], [40.0, 0.0, 0.0])) @ T_true[1]  # a scan of another place
    other = scans_at(*road, far[None], np.random.default_rng(5))[0]
    assert odometry.step(other, STEP_NS) is None  # too far to register: fitness or speed gate
    assert odometry.step((np.zeros((3, 3)), None), 2 * STEP_NS) is None  # too few points: the chain restarts
    with pytest.raises(FilterError, match="stamps must increase"):
        odometry.step(scans[2], STEP_NS)
    with pytest.raises(FilterError, match="min_fitness"):
        OdometryConfig(min_fitness=0.0)
    with pytest.raises(FilterError, match="2 scans for 3 stamps"):
        scan_odometry(scans[:2], np.arange(3, dtype=np.int64) * STEP_NS)


def test_filter_with_odometry_beats_constant_velocity_through_a_u_turn() -> None:
    """A CNN stand-in whose error is a 3 m bias that changes every second plus 1 m noise, and 10 % of
    frames 30 m off: constant velocity follows each bias; with odometry the filter averages them."""
    rng = np.random.default_rng(6)
    T_true = u_turn_drive(240)
    n = len(T_true)
    bias = np.repeat(rng.normal(0.0, 3.0, (n // 10 + 1, 3)) * [1, 1, 0.1], 10, axis=0)[:n]
    T_cnn = T_true.copy()
    T_cnn[:, :3, 3] += bias + rng.normal(0.0, 1.0, (n, 3)) * [1, 1, 0.1]
    outliers = rng.random(n) < 0.1
    T_cnn[outliers, :3, 3] += [30.0, 0.0, 0.0]
    motions = relative_motions(T_true)
    motions[1:, :3, 3] *= 1.0 + rng.normal(0.0, 0.02, (n - 1, 1))  # 2 % scale noise
    stamps = np.arange(n, dtype=np.int64) * STEP_NS
    config = FilterConfig(particles=500, sigma_position_m=4.0, sigma_orientation=0.02, gate_position_m=20.0,
                          position_noise_m=4.0)
    ev = odometry_filter(evaluate_sequence(stamps, T_cnn, T_true, config, rng=0), motions, config, 0)
    raw, pf, odom = (float(ev.metrics()[k]["translation_median_m"]) for k in ("raw", "pf", "odom"))
    assert odom < 0.6 * min(raw, pf)
    assert float(ev.metrics()["odom"]["rotation_median_deg"]) < 2.0


def test_a_measured_motion_moves_each_particle_in_its_own_frame() -> None:
    """Particles facing opposite ways step opposite ways in the world under the same camera motion."""
    pf = ParticleFilter(FilterConfig(particles=2, init_position_m=0.0, init_orientation_rad=0.0,
                                     odometry_translation_fraction=0.0, odometry_position_noise_m=0.0,
                                     odometry_rotation_noise_rad=0.0), rng=0)
    pf.step(np.eye(4), 0)
    pf.state[3:7, 1] = [0.0, 0.0, 1.0, 0.0]  # the second particle turned 180° about z
    forward = from_rotvec([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    pf.step(None, STEP_NS, motion=forward)
    assert np.allclose(pf.state[0:3, 0], [1.0, 0.0, 0.0]) and np.allclose(pf.state[0:3, 1], [-1.0, 0.0, 0.0])
    assert np.allclose(pf.state[7:10, 0], [10.0, 0.0, 0.0])  # the velocity becomes the motion's (m/s)
    with pytest.raises(InputError, match="motion: expected shape"):
        pf.step(None, 2 * STEP_NS, motion=np.eye(3)[:, :2])
