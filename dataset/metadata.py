"""A dataset's ``dataset.yaml``: what every split was built from and how, and the checks that let
a new split join an existing dataset (one calibration, one camera, one stored size).
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusionloc import __version__
from fusionloc.calib.camera import CameraModel
from fusionloc.calib.formats import Calibration, calibration_to_dict
from fusionloc.dataset.options import BuildOptions, options_record
from fusionloc.dataset.probe import BagReport
from fusionloc.dataset.rangechannel import MAX_RANGE_MM
from fusionloc.errors import DatasetError

COMPOSITION = "T_world_cam(t_image) = T_world_body(t_image) @ T_body_lidar @ inv(T_cam_lidar)"


def extent_m(T_world_cam: NDArray[np.float64]) -> tuple[float, float]:
    """Spatial extent (x span, y span) in metres of the camera positions in the world."""
    if len(T_world_cam) == 0:
        return 0.0, 0.0
    span = np.ptp(T_world_cam[:, :2, 3], axis=0)
    return float(span[0]), float(span[1])


def camera_dict(camera: CameraModel) -> dict[str, Any]:
    return {"model": camera.model, "width": camera.width, "height": camera.height,
            "K": [[float(v) for v in row] for row in camera.K], "distortion": [float(v) for v in camera.distortion]}


def check_compatible(existing: dict[str, Any], calib: Calibration, camera: CameraModel, size_wh: tuple[int, int],
                      root: Path, split: str) -> None:
    """Adding a split needs the dataset's calibration, intrinsics and stored size."""
    where = root / "dataset.yaml"
    splits = existing.get("splits") or {}
    if not isinstance(splits, (dict, list)):
        raise DatasetError(f"{where}: field 'splits' is {splits!r}, expected a mapping of split names")
    others = [s for s in splits if s != split]
    if not others:
        return
    old_size = existing.get("stored_size")
    if old_size != list(size_wh):
        raise DatasetError(f"{where}: field 'stored_size' is {old_size}, this build stores {list(size_wh)} "
                           "(a dataset has one stored size)")
    try:
        old_T = np.asarray(_section(existing, "calibration", where).get("T_cam_lidar"), float)
    except (TypeError, ValueError):
        old_T = np.zeros(0)
    if old_T.shape != (4, 4) or not np.allclose(old_T, calib.T_cam_lidar, atol=1e-9):
        raise DatasetError(f"{where}: field 'calibration.T_cam_lidar' differs from this build's calibration "
                           "(a dataset has one calibration)")
    if _section(existing, "camera", where).get("intrinsics") != camera_dict(camera):
        raise DatasetError(f"{where}: field 'camera.intrinsics' differs from this build's intrinsics")


def _section(data: dict[str, Any], key: str, where: Path) -> dict[str, Any]:
    """The mapping ``data[key]`` (empty when absent); anything else is an error naming the field."""
    value = data.get(key) or {}
    if not isinstance(value, dict):
        raise DatasetError(f"{where}: field '{key}' is {value!r}, expected a mapping")
    return value


def dataset_record(existing: dict[str, Any], opts: BuildOptions, calib: Calibration, calibration_source: str,
                   camera: CameraModel, plans: list[BagReport], size_wh: tuple[int, int], frames: int,
                   skipped: dict[str, int], span: tuple[float, float]) -> dict[str, Any]:
    """The dataset's ``dataset.yaml`` (the ``existing`` one) with this split added or replaced."""
    stored = camera.scaled(*size_wh)
    data: dict[str, Any] = {
        "fusionloc_dataset": 1,
        "tool": {"name": "build-dataset", "version": __version__},
        "calibration": {"source": calibration_source, **calibration_to_dict(calib)},
        "camera": {"source": plans[0].camera_source, "intrinsics": camera_dict(camera),
                   "stored_intrinsics": camera_dict(stored)},
        "stored_size": list(size_wh),
        "rgb": {"folder": "<split>/rgb", "format": "8-bit RGB PNG of the raw (distorted) image",
                "resize": "fusionloc.dataset.images.resize_rgb: INTER_AREA by the largest integer factor, "
                          "then INTER_LINEAR to the stored size"},
        "range": {"folder": "<split>/range", "format": "uint16 PNG", "unit": "mm", "empty": 0,
                  "mode": opts.range_mode, "max_m": MAX_RANGE_MM / 1000.0,
                  "projection": "full-resolution camera model with distortion and z-buffer, then the nearest "
                                "return per stored pixel (pixel centre floor((c + 0.5) * W_out / W))",
                  "deskew": opts.deskew},
        "pose": {"frame": "camera optical (x right, y down, z forward) in the world frame",
                 "composition": COMPOSITION,
                 "interpolation": "at the image header stamp: linear translation, SLERP rotation; never "
                                  "extrapolated beyond pose_tolerance_s, no interpolation across gaps longer "
                                  "than max_pose_gap_s",
                 "manifest": "dataset_<split>.txt: <split>/rgb/<n>.png X Y Z W P Q R (metres, quaternion w first)",
                 "tum": "<split>/poses.tum: t tx ty tz qx qy qz qw at image header stamps"},
        "splits": dict(existing.get("splits") or {}),
    }
    if opts.densify:
        data["range_dense"] = {"folder": "<split>/range_dense", "format": "uint16 PNG mm, 0 = still empty",
                               "fill": "empty pixels take the minimum range of their 5x5 neighbourhood "
                                       "(grey erosion of non-empty pixels); returns are kept"}
    split_options = options_record(opts)
    split_options["sync_tolerance_s"] = None if opts.sync_tolerance_ns is None else opts.sync_tolerance_ns * 1e-9
    data["splits"][opts.split] = {
        "frames": frames, "skipped": skipped, "extent_m": [round(span[0], 3), round(span[1], 3)],
        "created": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        "options": split_options,
        "pose_tolerance_s": opts.pose_tolerance_ns * 1e-9, "max_pose_gap_s": opts.max_pose_gap_ns * 1e-9,
        "association": {"sample_on": opts.sample_on,
                         "rule": "lidar: one sample per scan with the nearest image within the tolerance, an image "
                                 "serving at most one scan; camera: one sample per image with the nearest scan "
                                 "within the tolerance (default: half the median scan period)"},
        "bags": [p.describe() for p in plans],
    }
    return data
