"""LiDAR map stage: one filter step with the map at 1 000 particles against the same likelihood field
read through a SciPy KD-tree of the map, and one ICP refinement against Open3D's registration_icp,
on the synthetic road of :mod:`fusionloc.reloc.map_synthetic` and on the simulated campus (a map of
one summer pass of the avenue, scans of an autumn pass)."""

from __future__ import annotations

import time
from functools import partial

import numpy as np

from fusionloc.bench.common import BenchRow, check, median_seconds
from fusionloc.reloc.icp import IcpRefiner, open3d_refine
from fusionloc.reloc.lidar_map import map_normals
from fusionloc.reloc.map_likelihood import MapConfig, MapModel, voxel_subsample
from fusionloc.reloc.map_synthetic import STEP_NS, box_road, drive, scans_at
from fusionloc.reloc.particle_filter import POS, QUAT, FilterConfig, ParticleFilter

PARTICLES = 1000


def _world(frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    rng = np.random.default_rng(0)
    points = box_road(rng)
    from scipy.spatial import cKDTree

    T_true = drive(frames)
    return points, map_normals(points, 0.15), T_true, scans_at(points, cKDTree(points), T_true, rng, 20000)


def map_update_row(quick: bool) -> BenchRow:
    """Median ms of a full filter step (predict, scan subsample, likelihood field, CNN term, estimate,
    lost check, resample) after convergence; reference: the same Σ min(d, τ)² by cKDTree queries."""
    from scipy.spatial import cKDTree

    frames = 30 if quick else 60
    points, _, T_true, scans = _world(frames)
    model = MapModel(points, MapConfig(seed_position_std_m=(1.0, 0.5, 0.2)))
    pf = ParticleFilter(FilterConfig(particles=PARTICLES, sigma_position_m=3.0, sigma_orientation=0.02), 1, model)
    times = []
    for i in range(frames):
        start = time.perf_counter()
        pf.step(T_true[i], i * STEP_NS, scans[i])
        times.append(time.perf_counter() - start)
    ours = float(np.median(times[10:]) * 1e3)
    tree = cKDTree(points)
    scan = scans[-1][0][voxel_subsample(scans[-1][0], model.config.scan_voxel_m, model.config.scan_points,
                                        np.random.default_rng(2))]
    from fusionloc.reloc import quaternion as quat

    R = quat.to_matrix(pf.state[QUAT].T)  # (N,3,3)

    def kd_tree() -> None:
        world = np.einsum("nij,mj->nmi", R, scan) + pf.state[POS].T[:, None, :]
        d, _ = tree.query(world.reshape(-1, 3), distance_upper_bound=model.config.truncation_m)
        np.minimum(d, model.config.truncation_m).reshape(PARTICLES, -1)

    reference = median_seconds(kd_tree, 3 if quick else 7) * 1e3
    return BenchRow("pf-map-update-1k-ms", ours, reference, "ms/frame", reference / ours, "<= 15 ms",
                    check(ours, "<=", 15.0))


def icp_row(quick: bool) -> BenchRow:
    """Median ms of one gated ICP refinement from a pose 0.25 m / 0.5 deg off; reference: Open3D's
    point-to-plane registration_icp on the same scan and the map within 30 m (it rebuilds its KD-tree)."""
    from fusionloc.calib.transforms import from_rotvec

    points, normals, T_true, scans = _world(1)
    icp = IcpRefiner(points, normals)
    start = from_rotvec([0.0, 0.0, np.radians(0.5)], [0.25, -0.15, 0.05]) @ T_true[0]
    scan = scans[0][0]
    repeats = 5 if quick else 15
    ours = median_seconds(lambda: icp.refine(start, scan), repeats) * 1e3
    near = np.linalg.norm(icp.points[:, :2] - T_true[0, :2, 3], axis=1) < 30.0
    reference = median_seconds(lambda: open3d_refine(icp.points[near], icp.normals[near], start, scan, icp.config),
                               repeats) * 1e3
    return BenchRow("icp-refine-ms", ours, reference, "ms/frame", reference / ours, "<= 30 ms", check(ours, "<=", 30.0))


def _campus_icp_cases(scans: int) -> tuple[IcpRefiner, list[tuple[np.ndarray, np.ndarray]]]:
    """The ICP of a map of ``scans`` summer scans along a campus the demo does not use (world seed 11,
    one scan every 0.1 s of a drive), and autumn scans of 10 poses of the same drive, each with a start
    0.25 m / 0.5 deg off."""
    from fusionloc.calib.transforms import from_rotvec
    from fusionloc.reloc.lidar_map import MapOptions, accumulate_map, range_mask
    from fusionloc.sim.lidar import scan_lidar
    from fusionloc.sim.record import default_rig
    from fusionloc.sim.trajectory import loop_drive
    from fusionloc.sim.world import World, build_world

    summer, autumn = build_world(11, "train"), build_world(11, "test1")
    T_map_lidar = loop_drive(summer.length_m, 1).poses(np.arange(scans) * 0.1) @ default_rig().T_base_lidar
    rng = np.random.default_rng(0)

    def scan(world: World, T: np.ndarray) -> np.ndarray:
        p = scan_lidar(world, T, rng)
        xyz = np.stack([p["x"], p["y"], p["z"]], axis=1).astype(np.float64)
        return xyz[range_mask(xyz, MapOptions())]

    options = MapOptions()
    points, _ = accumulate_map(((i, scan(summer, T) @ T[:3, :3].T + T[:3, 3]) for i, T in enumerate(T_map_lidar)),
                               options)
    icp = IcpRefiner(points, map_normals(points, options.voxel_m))
    cases = []
    for i, T in enumerate(T_map_lidar[5::max(1, scans // 10)][:10]):
        start = T @ from_rotvec([0.0, 0.0, np.radians(0.5)], [0.25 * np.cos(i), 0.25 * np.sin(i), 0.05])  # LiDAR frame
        cases.append((start, scan(autumn, T)))
    return icp, cases


def campus_icp_row(quick: bool) -> BenchRow:
    """Median ms of one gated ICP refinement on the campus over 10 autumn scans; reference: Open3D's
    registration_icp on the same scan and the map within 30 m (it rebuilds its KD-tree each call)."""
    icp, cases = _campus_icp_cases(60 if quick else 120)
    ours, reference = [], []
    for start, points in cases:
        near = np.linalg.norm(icp.points[:, :2] - start[:2, 3], axis=1) < 30.0
        target = icp.points[near], icp.normals[near]
        ours.append(median_seconds(partial(icp.refine, start, points), 3))
        reference.append(median_seconds(partial(open3d_refine, *target, start, points, icp.config), 1 if quick else 3))
    ms, ref_ms = float(np.median(ours) * 1e3), float(np.median(reference) * 1e3)
    return BenchRow("icp-refine-campus-ms", ms, ref_ms, "ms/frame", ref_ms / ms, "<= 30 ms", check(ms, "<=", 30.0))


def rows(quick: bool) -> list[BenchRow]:
    return [map_update_row(quick), icp_row(quick), campus_icp_row(quick)]
