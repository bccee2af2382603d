"""The rig simulator: a procedural campus in changing seasons, a VLP-16 and a camera, drives and
target sweeps recorded as ROS bags with their ground truth.

Public API (each name lives in the module given, and is imported from it on first use)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fusionloc.exports import lazy_exports

if TYPE_CHECKING:
    from fusionloc.sim.camera import render_camera
    from fusionloc.sim.conditions import CONDITIONS, Condition, get_condition
    from fusionloc.sim.lidar import scan_lidar
    from fusionloc.sim.record import DriveConfig, SweepConfig, record_calib_sweep, record_drive, rig_from_seed
    from fusionloc.sim.sweep import simulated_sweep
    from fusionloc.sim.world import World, build_world

__all__, __getattr__ = lazy_exports(__name__, {
    "render_camera": "camera", "CONDITIONS": "conditions", "Condition": "conditions", "get_condition": "conditions",
    "scan_lidar": "lidar", "DriveConfig": "record", "SweepConfig": "record", "record_calib_sweep": "record",
    "record_drive": "record", "rig_from_seed": "record", "simulated_sweep": "sweep", "World": "world",
    "build_world": "world",
})
