"""Streaming relocalization (Jo et al. 2019, Algorithm 1) for a robot's node.

For each camera image and LiDAR scan: render the range channel exactly as ``build-dataset`` does
(:func:`fusionloc.dataset.rangechannel.range_channel_mm` at the dataset's stored size, RGB resized
with :func:`fusionloc.dataset.images.resize_rgb`), regress ``T_world_cam`` with the trained PoseNet,
and update the particle filter::

    reloc = Relocalizer("runs/rgbd", read_calibration("calib.yaml"), FilterConfig())
    T_world_cam, covariance = reloc.step(rgb_uint8, points_lidar, stamp_ns)

With a map (``map_model`` and ``icp``) the filter also weighs each scan against the map (the CNN
seeds it) and the output pose is the ICP refinement of its estimate when ICP's gates pass (which also
corrects the particles, ``reloc.evaluate.map_step``), else the estimate; ``point_times_s`` (seconds
after ``stamp_ns`` per point) lets the scan be motion-compensated. With ``odometry`` the filter
predicts each frame with the camera's motion since the previous one, registered from their scans
(:class:`fusionloc.reloc.odometry.ScanOdometry`), instead of constant velocity.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusionloc.calib.formats import Calibration
from fusionloc.calib.projection import RangeMode
from fusionloc.calib.transforms import check_shape
from fusionloc.dataset.images import resize_rgb
from fusionloc.dataset.rangechannel import range_channel_mm
from fusionloc.errors import FilterError, InputError
from fusionloc.reloc.evaluate import map_step
from fusionloc.reloc.icp import IcpRefiner
from fusionloc.reloc.map_likelihood import MapModel
from fusionloc.reloc.odometry import OdometryConfig, ScanOdometry
from fusionloc.reloc.particle_filter import FilterConfig, ParticleFilter
from fusionloc.rng import RngLike

Array = NDArray[np.float64]
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RenderSettings:
    """How the training dataset stored its frames: size (W, H) and range mode."""

    size_wh: tuple[int, int]
    range_mode: RangeMode
    source: str


def render_settings(run_dir: str | os.PathLike[str], predictor: Any) -> RenderSettings:
    """The stored size and range mode of the dataset a run was trained on: from its checkpoint, else
    (runs saved without them) from the training dataset's ``dataset.yaml``; when neither says, the
    network's input size and Euclidean range are assumed, with a warning."""
    from fusionloc.dataset.layout import read_dataset_yaml, stored_frames
    from fusionloc.errors import DatasetError, TrainingError
    from fusionloc.reloc.run_config import CONFIG_FILE, read_config

    frames, source = predictor.stored_frames, f"{predictor.source} (stored frames)"
    if frames is None:
        try:
            dataset = read_config(Path(run_dir) / CONFIG_FILE).get("dataset")
            source = f"{dataset}/dataset.yaml"
            frames = stored_frames(read_dataset_yaml(str(dataset)), source) if dataset else None
        except (DatasetError, TrainingError, OSError):
            frames = None
    if frames is not None:
        width, height = frames["size_wh"]
        return RenderSettings((int(width), int(height)), frames["range_mode"], source)
    log.warning("%s: training dataset not found; assuming %dx%d frames with euclidean range", run_dir,
                *predictor.resize_wh)
    return RenderSettings((int(predictor.resize_wh[0]), int(predictor.resize_wh[1])), "euclidean",
                          "network input size")


@dataclass(frozen=True)
class FrameResult:
    """One relocalized frame: the output pose (filtered unless the filter is off), its covariance
    (6,6) over [position m, rotation vector rad] or None, the network's pose and the filter events."""

    stamp_ns: int
    T_world_cam: Array
    covariance: Array | None
    T_world_cam_raw: Array
    events: tuple[str, ...]
    ess: float = float("nan")
    T_world_cam_filter: Array | None = None  # with a map: the filter's estimate before ICP
    icp_accepted: bool = False
    motion: Array | None = None  # with odometry: the camera's motion T_prev_cur since the last frame, if registered


class Relocalizer:
    """A trained run, the LiDAR-camera calibration and (optionally) the particle filter; ``range_only``,
    ``gated`` and ``crops`` say how the network is queried (:class:`fusionloc.reloc.inference.Predictor`)."""

    def __init__(self, run: str | os.PathLike[str] | Any, calib: Calibration, pf_config: FilterConfig | None = None,
                 *, use_pf: bool = True, settings: RenderSettings | None = None, device: str = "cpu",
                 which: str = "best", rng: RngLike = 0, map_model: MapModel | None = None,
                 icp: IcpRefiner | None = None, range_only: bool = False, gated: bool = False,
                 crops: int = 1, odometry: OdometryConfig | None = None) -> None:
        if isinstance(run, (str, os.PathLike)):
            from fusionloc.reloc.inference import load_run

            self.predictor = load_run(run, device=device, which=which, range_only=range_only, gated=gated,
                                      crops=crops)
            if gated:
                self.predictor.appearance()  # read the training frames now, not at the first frame
            self.settings = settings or render_settings(run, self.predictor)
        else:  # an already loaded Predictor
            self.predictor = run
            size_wh = (int(run.resize_wh[0]), int(run.resize_wh[1]))
            self.settings = settings or RenderSettings(size_wh, "euclidean", "network input size")
        self.calib = calib
        if (map_model is None) != (icp is None) or (map_model is not None and not use_pf):
            raise FilterError("map_model and icp go together, and with the particle filter")
        self.filter = ParticleFilter(pf_config or FilterConfig(), rng, map_model) if use_pf else None
        self.icp = icp
        if odometry is not None and not use_pf:
            raise FilterError("odometry drives the particle filter: it needs use_pf")
        self.odometry = None if odometry is None else ScanOdometry(odometry)
        self.last: FrameResult | None = None

    @property
    def channels(self) -> str:
        return str(self.predictor.channels)

    @property
    def needs_scan(self) -> bool:
        return self.channels == "rgbd"

    def network_input(self, rgb_image: ArrayLike, scan_points_lidar: ArrayLike | None
                      ) -> tuple[NDArray[np.uint8], NDArray[np.uint16] | None]:
        """RGB (h,w,3) and range (h,w) mm at the stored size, as ``build-dataset`` writes them."""
        rgb = np.asarray(rgb_image)
        camera = self.calib.camera
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise InputError(f"rgb_image: expected (H,W,3) uint8, got {rgb.dtype} {rgb.shape}")
        if (rgb.shape[1], rgb.shape[0]) != camera.size:
            raise InputError(f"rgb_image: image is {rgb.shape[1]}x{rgb.shape[0]} but the calibration's camera "
                             f"is {camera.width}x{camera.height}")
        rgb_stored = resize_rgb(rgb, self.settings.size_wh)
        if not self.needs_scan:
            return rgb_stored, None
        if scan_points_lidar is None:
            raise FilterError("scan_points_lidar: this run uses rgbd input, a LiDAR scan is needed for every frame")
        points = check_shape(scan_points_lidar, (None, 3), "scan_points_lidar")
        range_mm = range_channel_mm(points, self.calib.T_cam_lidar, camera, self.settings.size_wh,
                                    self.settings.range_mode)
        return rgb_stored, range_mm

    def step(self, rgb_image: ArrayLike, scan_points_lidar: ArrayLike | None,
             stamp_ns: int, point_times_s: ArrayLike | None = None) -> tuple[Array, Array | None]:
        """(T_world_cam (4,4), covariance (6,6) or None without the filter) for one frame."""
        rgb, range_mm = self.network_input(rgb_image, scan_points_lidar)
        T_raw = self.predictor.predict(rgb, range_mm)
        if self.filter is None:
            self.last = FrameResult(int(stamp_ns), T_raw, None, T_raw, ())
            return T_raw, None
        scan = None
        if self.icp is not None or self.odometry is not None:
            if scan_points_lidar is None:
                raise FilterError("scan_points_lidar: with a map or odometry, a LiDAR scan is needed for every frame")
            T = self.calib.T_cam_lidar
            points = check_shape(scan_points_lidar, (None, 3), "scan_points_lidar") @ T[:3, :3].T + T[:3, 3]
            times = None if point_times_s is None else np.asarray(point_times_s, dtype=np.float64)
            scan = (points, times)
        motion = None if self.odometry is None else self.odometry.step(scan, int(stamp_ns))
        if self.icp is None:
            result = self.filter.step(T_raw, int(stamp_ns), motion=motion)
            self.last = FrameResult(int(stamp_ns), result.T_world_cam, result.covariance, T_raw, result.events,
                                    result.ess, motion=motion)
            return result.T_world_cam, result.covariance
        result, T_out, accepted = map_step(self.filter, self.icp, T_raw, int(stamp_ns), scan, motion)
        self.last = FrameResult(int(stamp_ns), T_out, result.covariance, T_raw, result.events, result.ess,
                                result.T_world_cam, accepted, motion)
        return T_out, result.covariance
