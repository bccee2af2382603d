"""A calibration sweep rendered in memory (as ``sim-rig calib-sweep`` records it), with its ground truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusionloc.calib.frames import CameraImage, LidarScan, Recording
from fusionloc.calib.target import DEFAULT_TARGET
from fusionloc.sim.camera import render_camera
from fusionloc.sim.lidar import scan_lidar
from fusionloc.sim.record import SWEEP_RIG_XY, rig_from_seed
from fusionloc.sim.trajectory import static_pose, sweep_poses
from fusionloc.sim.world import build_world

SIM_SCAN_PERIOD_NS = 100_000_000


@dataclass
class SimulatedSweep:
    """A sweep rendered in memory by the rig simulator, with its ground truth."""

    recording: Recording
    T_cam_lidar: np.ndarray
    T_lidar_boards: list[np.ndarray]
    scans_per_pose: int


def simulated_sweep(poses: int, extrinsic_seed: int, *, resolution: tuple[int, int] = (640, 360),
                    scans_per_pose: int = 3, seed: int = 0, board: bool = True) -> SimulatedSweep:
    """A static rig (as ``sim-rig calib-sweep``) facing the default board at ``poses`` placements:
    ``scans_per_pose`` scans and one image per scan, stamps at 10 Hz; ``board=False`` leaves it out."""
    rng = np.random.default_rng(seed)
    world = build_world(0, "train", pedestrians=0)
    rig = rig_from_seed(extrinsic_seed, resolution)
    T_map_base = static_pose(*SWEEP_RIG_XY)
    T_map_lidar = T_map_base @ rig.T_base_lidar
    T_map_cam = T_map_base @ rig.T_base_cam
    scans, images, boards = [], [], []
    for i, placement in enumerate(sweep_poses(poses, rng)):
        scene = world.with_board(DEFAULT_TARGET, T_map_lidar @ placement.T_lidar_board) if board else world
        boards.append(placement.T_lidar_board)
        image = render_camera(scene, T_map_cam, rig.camera, rng)
        for k in range(scans_per_pose):
            stamp = (i * scans_per_pose + k) * SIM_SCAN_PERIOD_NS
            cloud = scan_lidar(scene, T_map_lidar, rng)
            xyz = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1).astype(np.float64)
            scans.append(LidarScan.build(stamp, xyz, cloud["ring"], intensity=cloud["intensity"]))
            images.append(CameraImage(stamp, image))
    recording = Recording(scans, images, rig.camera, None, f"sim sweep {extrinsic_seed}")
    return SimulatedSweep(recording, rig.T_cam_lidar, boards, scans_per_pose)
