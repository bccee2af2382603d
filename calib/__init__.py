"""LiDAR-camera extrinsic calibration: sensor models, transforms, the Velas target and edge solvers.

Public API (each name lives in the module given, and is imported from it on first use)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fusionloc.exports import lazy_exports

if TYPE_CHECKING:
    from fusionloc.calib.camera import CameraModel, pinhole
    from fusionloc.calib.formats import Calibration, read_calibration, read_camera_yaml, write_calibration
    from fusionloc.calib.frames import CameraImage, LidarScan, Recording
    from fusionloc.calib.pipeline import CalibConfig, CalibrationRun, calibrate
    from fusionloc.calib.target import TargetBoard
    from fusionloc.calib.transforms import invert, transform_error, transform_points

__all__, __getattr__ = lazy_exports(__name__, {
    "CameraModel": "camera", "pinhole": "camera",
    "Calibration": "formats", "read_calibration": "formats", "read_camera_yaml": "formats",
    "write_calibration": "formats",
    "CameraImage": "frames", "LidarScan": "frames", "Recording": "frames",
    "CalibConfig": "pipeline", "CalibrationRun": "pipeline", "calibrate": "pipeline",
    "TargetBoard": "target",
    "invert": "transforms", "transform_error": "transforms", "transform_points": "transforms",
})
