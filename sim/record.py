"""Recording of simulated drives and calibration sweeps into ROS bags with ground truth.

API:

- ``Rig`` (``T_base_lidar``, ``T_base_cam``, ``camera``; ``T_cam_lidar``), ``default_rig(resolution)``
  (camera 0.25 m in front of and 0.12 m above the LiDAR, looking forward; a ZED-like left camera),
  ``rig_from_seed(extrinsic_seed, resolution)`` (the camera moved within 10 deg / 20 cm of it),
  ``zed_left_camera(width, height)``.
- ``DriveConfig`` / ``record_drive(out, config, overwrite=False) -> RecordSummary``: a loop drive.
- ``SweepConfig`` / ``record_calib_sweep(out, config, overwrite=False) -> RecordSummary``: a static
  rig facing the 4-hole board held about 1 s at each of N poses.

Output folder: ``recording.bag`` (ros1) or ``recording/`` (rosbag2, sqlite3 or mcap storage),
``truth.yaml`` (true ``T_cam_lidar`` and intrinsics in the project's calibration format; ``extra``
holds seeds, condition, ``T_base_lidar``, ``T_base_cam``, target geometry and board poses),
``gt.tum`` (camera optical frame in ``map`` at every camera stamp) and ``config.yaml`` (the config,
reloaded by ``read_config(path)``). Everything is written into a
temporary folder renamed onto ``out`` at the end. Topics: ``/velodyne_points`` (10 Hz, stamp = start
of the revolution, ``time`` = offset after it), ``/camera/image_raw`` (rgb8) or
``/camera/image_raw/compressed`` (JPEG), ``/camera/camera_info``, ``/odom`` (base_link in map,
100 Hz) and ``/tf_static``. Camera stamps run at ``camera_hz`` with a fixed phase offset from the
scans. Same config -> byte-identical messages.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray
from tqdm import tqdm

from fusionloc import __version__
from fusionloc.atomic import atomic_dir
from fusionloc.calib.camera import CameraModel, pinhole
from fusionloc.calib.target import DEFAULT_TARGET, TargetBoard
from fusionloc.calib.transforms import R_BODY_OPTICAL, from_rotvec, invert, make_transform
from fusionloc.config import config_from_dict, config_to_dict, read_yaml_mapping
from fusionloc.dataset.rosmsg import BAG_FORMATS
from fusionloc.errors import FormatError, SimulationError
from fusionloc.rng import as_generator
from fusionloc.sim.camera import render_camera
from fusionloc.sim.conditions import Condition, get_condition
from fusionloc.sim.lidar import VLP16, scan_lidar
from fusionloc.sim.trajectory import loop_drive, static_pose, sweep_poses
from fusionloc.sim.world import World, build_world

log = logging.getLogger(__name__)
Array = NDArray[np.float64]

START_STAMP_NS = 1_700_000_000_000_000_000   # fixed start of every recording
CAMERA_PHASE_NS = 13_700_000                  # camera stamps are offset from the scan stamps
ODOM_PERIOD_NS = 10_000_000                   # 100 Hz
FRAME_MAP, FRAME_BASE, FRAME_LIDAR, FRAME_CAMERA = "map", "base_link", "velodyne", "camera_optical"
TOPIC_POINTS = "/velodyne_points"
TOPIC_IMAGE = "/camera/image_raw"
TOPIC_IMAGE_COMPRESSED = "/camera/image_raw/compressed"
TOPIC_CAMERA_INFO = "/camera/camera_info"
TOPIC_ODOM = "/odom"
SWEEP_RIG_XY = (30.0, -1.75)                  # where the rig stands for a calibration sweep
# optical frame (x right, y down, z forward) in base axes (x forward, y left, z up)
LIDAR_HEIGHT_M = 1.9
CAMERA_IN_LIDAR_M = (0.25, 0.0, 0.12)         # in front of and above the LiDAR
MAX_EXTRINSIC_ROT_RAD = np.radians(10.0)
MAX_EXTRINSIC_TRANS_M = 0.2


def zed_left_camera(width: int = 1280, height: int = 720) -> CameraModel:
    """A ZED-like left camera: 1280x720, fx = fy = 700, plumb_bob distortion; rescaled to ``width`` x ``height``."""
    cam = pinhole(1280, 720, 700.0, 700.0, 641.3, 358.2, (-0.17, 0.025, 0.0006, -0.0004, 0.0))
    return cam if (width, height) == (1280, 720) else cam.scaled(width, height)


@dataclass(frozen=True)
class Rig:
    """Sensor placement on base_link and the camera intrinsics."""

    T_base_lidar: Array
    T_base_cam: Array
    camera: CameraModel

    @property
    def T_cam_lidar(self) -> Array:
        return invert(self.T_base_cam) @ self.T_base_lidar


def default_rig(resolution: tuple[int, int] = (1280, 720)) -> Rig:
    T_base_lidar = make_transform(np.eye(3), (0.0, 0.0, LIDAR_HEIGHT_M))
    T_base_cam = make_transform(R_BODY_OPTICAL, np.array(CAMERA_IN_LIDAR_M) + (0.0, 0.0, LIDAR_HEIGHT_M))
    return Rig(T_base_lidar, T_base_cam, zed_left_camera(*resolution))


def rig_from_seed(extrinsic_seed: int | None, resolution: tuple[int, int] = (1280, 720)) -> Rig:
    """The default rig, or with ``extrinsic_seed`` the camera moved by a random rotation of at most
    10 deg (uniform axis) and a random translation of at most 20 cm (uniform in the ball)."""
    rig = default_rig(resolution)
    if extrinsic_seed is None:
        return rig
    gen = as_generator(extrinsic_seed)
    axis = gen.normal(size=3)
    angle = gen.uniform(0.0, MAX_EXTRINSIC_ROT_RAD)
    direction = gen.normal(size=3)
    radius = MAX_EXTRINSIC_TRANS_M * gen.uniform() ** (1 / 3)
    delta = from_rotvec(axis / np.linalg.norm(axis) * angle, direction / np.linalg.norm(direction) * radius)
    # the camera moves about its own centre: T_base_cam' = T_base_cam @ delta
    return Rig(rig.T_base_lidar, rig.T_base_cam @ delta, rig.camera)


# --- configs ----------------------------------------------------------------------------------
def _check_common(fmt: str, resolution: tuple[int, int], camera_hz: float, seeds: dict[str, Any]) -> None:
    if fmt not in BAG_FORMATS:
        raise SimulationError(f"format: expected one of {list(BAG_FORMATS)}, got {fmt!r}")
    w, h = resolution
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise SimulationError(f"resolution: expected 16..8192 pixels per side, got {w}x{h}")
    if not (np.isfinite(camera_hz) and 0.5 <= camera_hz <= 200):
        raise SimulationError(f"camera_hz: expected 0.5 .. 200 Hz, got {camera_hz}")
    for name, value in seeds.items():
        if value is not None and (not isinstance(value, int) or value < 0):
            raise SimulationError(f"{name}: expected a non-negative integer seed, got {value!r}")


@dataclass(frozen=True)
class DriveConfig:
    """``sim-rig drive``: ``frames`` LiDAR scans at 10 Hz along a loop drive under ``condition``, or, with
    ``loops`` > 0, as many scans as it takes to drive that many loops (both lanes and U-turns); with
    ``images`` > 0 the camera rate is set so that that many images spread over the drive (instead of
    ``camera_hz``)."""

    condition: str = "train"
    frames: int = 100
    loops: float = 0.0
    images: int = 0
    seed: int = 0
    world_seed: int = 0
    format: str = "ros1"
    resolution: tuple[int, int] = (1280, 720)
    camera_hz: float = 30.0
    pedestrians: int | None = None      # None: the condition's default
    extrinsic_seed: int | None = None
    compressed: bool = False
    sun_deg: tuple[float, float] | None = None  # (azimuth, elevation): the season at another hour; None: its own

    def __post_init__(self) -> None:
        get_condition(self.condition)
        if self.sun_deg is not None and not (len(self.sun_deg) == 2 and -360.0 <= self.sun_deg[0] <= 360.0
                                             and 0.0 < self.sun_deg[1] <= 90.0):
            raise SimulationError(f"sun_deg: expected (azimuth in [-360, 360], elevation in (0, 90]) degrees, "
                                  f"got {self.sun_deg!r}")
        if not (isinstance(self.frames, int) and self.frames >= 1):
            raise SimulationError(f"frames: expected a positive number of scans, got {self.frames!r}")
        if not (0.0 <= self.loops <= 100.0):
            raise SimulationError(f"loops: expected 0 (use frames) .. 100 loops, got {self.loops!r}")
        if not (isinstance(self.images, int) and self.images >= 0):
            raise SimulationError(f"images: expected 0 (use camera_hz) or a number of images, got {self.images!r}")
        if self.pedestrians is not None and self.pedestrians < 0:
            raise SimulationError(f"pedestrians: expected a count >= 0, got {self.pedestrians}")
        _check_common(self.format, self.resolution, self.camera_hz,
                      {"seed": self.seed, "world_seed": self.world_seed, "extrinsic_seed": self.extrinsic_seed})

    def lighting(self) -> Condition:
        """The condition the drive is recorded under: ``condition``, lit from ``sun_deg`` when given."""
        cond = get_condition(self.condition)
        if self.sun_deg is None:
            return cond
        return dataclasses.replace(cond, sun_azimuth_rad=float(np.radians(self.sun_deg[0])),
                                   sun_elevation_rad=float(np.radians(self.sun_deg[1])))

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "drive config") -> DriveConfig:
        return config_from_dict(cls, data, source, SimulationError)


@dataclass(frozen=True)
class SweepConfig:
    """``sim-rig calib-sweep``: a static rig facing ``target`` at ``poses`` placements, ``hold_scans`` each."""

    poses: int = 8
    target: dict[str, float] = field(default_factory=DEFAULT_TARGET.to_dict)
    seed: int = 0
    world_seed: int = 0
    condition: str = "train"
    format: str = "ros1"
    resolution: tuple[int, int] = (1280, 720)
    camera_hz: float = 30.0
    hold_scans: int = 10                # 1 s at 10 Hz
    pedestrians: int = 0
    extrinsic_seed: int | None = None
    compressed: bool = False

    def __post_init__(self) -> None:
        get_condition(self.condition)
        TargetBoard.from_dict(self.target, "target")
        if not (isinstance(self.poses, int) and self.poses >= 1):
            raise SimulationError(f"poses: expected a positive number of board poses, got {self.poses!r}")
        if not (isinstance(self.hold_scans, int) and self.hold_scans >= 1):
            raise SimulationError(f"hold_scans: expected a positive number of scans, got {self.hold_scans!r}")
        if self.pedestrians < 0:
            raise SimulationError(f"pedestrians: expected a count >= 0, got {self.pedestrians}")
        _check_common(self.format, self.resolution, self.camera_hz,
                      {"seed": self.seed, "world_seed": self.world_seed, "extrinsic_seed": self.extrinsic_seed})

    @property
    def board(self) -> TargetBoard:
        return TargetBoard.from_dict(self.target, "target")

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "sweep config") -> SweepConfig:
        return config_from_dict(cls, data, source, SimulationError)


def read_config(path: str | Path) -> DriveConfig | SweepConfig:
    """The config a recording was made with, from its ``config.yaml``."""

    p = Path(path)
    data = read_yaml_mapping(p)
    if len(data) != 1 or next(iter(data)) not in ("drive", "calib-sweep"):
        raise FormatError(f"{p}: expected one top-level key 'drive' or 'calib-sweep'")
    kind, values = next(iter(data.items()))
    cls = DriveConfig if kind == "drive" else SweepConfig
    return cls.from_dict(values, f"{p}: {kind}")


@dataclass(frozen=True)
class RecordSummary:
    """What a recording holds: output folder, bag path, message counts per topic, duration."""

    out: Path
    bag: Path
    counts: dict[str, int]
    duration_s: float


# --- recording ---------------------------------------------------------------------------------
def _bag_name(fmt: str) -> str:
    return "recording.bag" if fmt == "ros1" else "recording"


def _camera_stamps(start_ns: int, end_ns: int, hz: float) -> NDArray[np.int64]:
    period = 1e9 / hz
    n = int(np.floor((end_ns - start_ns - CAMERA_PHASE_NS) / period)) + 1
    stamps = start_ns + CAMERA_PHASE_NS + np.round(np.arange(max(n, 0)) * period).astype(np.int64)
    return stamps[stamps < end_ns]


def _seconds(stamp_ns: int) -> float:
    return (int(stamp_ns) - START_STAMP_NS) * 1e-9


@dataclass(frozen=True)
class _Plan:
    """Everything a recording needs: world(s) over time, the base pose over time, stamps."""

    world_at: Callable[[float], World]
    T_map_base: Callable[[NDArray[np.float64]], Array]   # times_s (K,) -> (K,4,4)
    scan_stamps: NDArray[np.int64]
    camera_stamps: NDArray[np.int64]
    odom_stamps: NDArray[np.int64]


def _events(plan: _Plan) -> Iterator[tuple[int, int]]:
    """(stamp_ns, kind) in time order; kind 0 odom, 1 scan, 2 image (odom first at equal stamps)."""
    stamps = np.concatenate([plan.odom_stamps, plan.scan_stamps, plan.camera_stamps])
    kinds = np.concatenate([np.zeros(len(plan.odom_stamps), int), np.ones(len(plan.scan_stamps), int),
                            np.full(len(plan.camera_stamps), 2)])
    for i in np.lexsort((kinds, stamps)):
        yield int(stamps[i]), int(kinds[i])


def _write_recording(tmp: Path, fmt: str, rig: Rig, plan: _Plan, seed: int, compressed: bool,
                     desc: str) -> dict[str, int]:
    from fusionloc.dataset.bagwrite import BagWriter

    lidar_rng = as_generator([seed, 101])
    camera_rng = as_generator([seed, 102])
    counts: dict[str, int] = {}
    image_topic = TOPIC_IMAGE_COMPRESSED if compressed else TOPIC_IMAGE
    events = list(_events(plan))
    with BagWriter(tmp / _bag_name(fmt), fmt) as bag:  # type: ignore[arg-type]
        bag.add_tf_static(START_STAMP_NS, [(FRAME_BASE, FRAME_LIDAR, rig.T_base_lidar),
                                           (FRAME_BASE, FRAME_CAMERA, rig.T_base_cam)])
        counts["/tf_static"] = 1
        for stamp, kind in tqdm(events, desc=desc, unit="msg", smoothing=0.05, leave=False, disable=None):
            t = _seconds(stamp)
            if kind == 0:
                bag.add_odometry(TOPIC_ODOM, stamp, FRAME_MAP, FRAME_BASE, plan.T_map_base(np.array([t]))[0])
                topic = TOPIC_ODOM
            elif kind == 1:
                def pose_fn(dt: NDArray[np.float64], t0: float = t) -> Array:
                    return plan.T_map_base(t0 + dt) @ rig.T_base_lidar
                points = scan_lidar(plan.world_at(t), pose_fn, lidar_rng, t_s=t)
                bag.add_pointcloud2(TOPIC_POINTS, stamp, FRAME_LIDAR, points)
                topic = TOPIC_POINTS
            else:
                T_map_cam = plan.T_map_base(np.array([t]))[0] @ rig.T_base_cam
                image = render_camera(plan.world_at(t), T_map_cam, rig.camera, camera_rng, t_s=t)
                if compressed:
                    bag.add_compressed_image(image_topic, stamp, FRAME_CAMERA, image, fmt="jpeg")
                else:
                    bag.add_image(image_topic, stamp, FRAME_CAMERA, image, encoding="rgb8")
                bag.add_camera_info(TOPIC_CAMERA_INFO, stamp, FRAME_CAMERA, rig.camera)
                counts[TOPIC_CAMERA_INFO] = counts.get(TOPIC_CAMERA_INFO, 0) + 1
                topic = image_topic
            counts[topic] = counts.get(topic, 0) + 1
    return counts


def _nested_list(T: Array) -> list[list[float]]:
    return [[float(v) for v in row] for row in T]


def _write_truth(tmp: Path, rig: Rig, plan: _Plan, config: DriveConfig | SweepConfig, kind: str,
                 extra: dict[str, Any]) -> None:
    from fusionloc.calib.formats import Calibration, write_calibration
    from fusionloc.dataset.tum import write_tum

    t_cam = np.array([_seconds(s) for s in plan.camera_stamps])
    T_map_cam = plan.T_map_base(t_cam) @ rig.T_base_cam if len(t_cam) else np.zeros((0, 4, 4))
    write_tum(tmp / "gt.tum", plan.camera_stamps, T_map_cam,
              comment=f"sim-rig {kind}: {FRAME_CAMERA} in {FRAME_MAP} at every camera stamp")
    info = {"simulation": {"kind": kind, "config": config.to_dict(),
                           "tf_frames": {"map": FRAME_MAP, "base": FRAME_BASE},
                           "start_stamp_ns": START_STAMP_NS, "scan_stamp": "start of revolution",
                           "lidar": {"beams": len(VLP16.elevations_deg), "range_sigma_m": VLP16.range_sigma_m,
                                     "azimuth_step_deg": VLP16.azimuth_step_deg, "rate_hz": VLP16.rate_hz}},
            "condition": config.condition, "lighting": plan.world_at(0.0).condition.to_dict(),
            "seeds": {"seed": config.seed, "world_seed": config.world_seed, "extrinsic_seed": config.extrinsic_seed},
            "T_base_lidar": _nested_list(rig.T_base_lidar), "T_base_cam": _nested_list(rig.T_base_cam), **extra}
    provenance = {"tool": "sim-rig", "version": __version__, "inputs": []}
    write_calibration(tmp / "truth.yaml", Calibration(rig.T_cam_lidar, rig.camera, provenance=provenance,
                                                      extra=info, lidar_frame=FRAME_LIDAR,
                                                      camera_frame=FRAME_CAMERA))
    (tmp / "config.yaml").write_text(yaml.safe_dump({kind: config.to_dict()}, sort_keys=False), encoding="utf-8")


def _stamps(n_scans: int, camera_hz: float) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    period_ns = int(round(1e9 / VLP16.rate_hz))
    scans = START_STAMP_NS + np.arange(n_scans, dtype=np.int64) * period_ns
    end = START_STAMP_NS + n_scans * period_ns
    odom = START_STAMP_NS + np.arange((end - START_STAMP_NS) // ODOM_PERIOD_NS + 1, dtype=np.int64) * ODOM_PERIOD_NS
    return scans, _camera_stamps(START_STAMP_NS, end, camera_hz), odom


def record_drive(out: str | Path, config: DriveConfig, *, overwrite: bool = False) -> RecordSummary:
    """Record a loop drive into ``out`` (see the module docstring)."""
    world = build_world(config.world_seed, config.lighting(), pedestrians=config.pedestrians)
    rig = rig_from_seed(config.extrinsic_seed, config.resolution)
    drive = loop_drive(world.length_m, as_generator([config.seed, 100]))
    n_scans = config.frames if config.loops == 0 else \
        int(np.ceil(drive.seconds_to_cover(config.loops * drive.perimeter_m) * VLP16.rate_hz))
    camera_hz = config.camera_hz if config.images == 0 else config.images * VLP16.rate_hz / n_scans
    _check_common(config.format, config.resolution, camera_hz, {})
    scans, cams, odom = _stamps(n_scans, camera_hz)
    plan = _Plan(lambda t: world, drive.poses, scans, cams, odom)
    extra = {"pedestrians": len(world.walkers),
             "drive": {"lateral_offset_m": drive.lateral_offset_m, "base_speed_mps": drive.base_speed_mps,
                       "start_arclength_m": drive.start_arclength_m, "perimeter_m": drive.perimeter_m,
                       "scans": n_scans, "camera_hz": camera_hz},
             "target": DEFAULT_TARGET.to_dict()}
    return _record(out, config, rig, plan, "drive", extra, overwrite)


def record_calib_sweep(out: str | Path, config: SweepConfig, *, overwrite: bool = False) -> RecordSummary:
    """Record a static calibration sweep into ``out`` (see the module docstring)."""
    board = config.board
    world = build_world(config.world_seed, config.condition, pedestrians=config.pedestrians)
    rig = rig_from_seed(config.extrinsic_seed, config.resolution)
    T_map_base = static_pose(*SWEEP_RIG_XY)
    placements = sweep_poses(config.poses, as_generator([config.seed, 200]))
    T_map_lidar = T_map_base @ rig.T_base_lidar
    T_map_boards = [T_map_lidar @ p.T_lidar_board for p in placements]
    worlds = [world.with_board(board, T) for T in T_map_boards]
    hold_s = config.hold_scans / VLP16.rate_hz
    scans, cams, odom = _stamps(config.poses * config.hold_scans, config.camera_hz)

    def world_at(t_s: float) -> World:
        return worlds[min(int(np.floor(t_s / hold_s + 1e-9)), len(worlds) - 1)]

    def poses(times_s: NDArray[np.float64]) -> Array:
        return np.broadcast_to(T_map_base, (len(np.atleast_1d(times_s)), 4, 4)).copy()

    plan = _Plan(world_at, poses, scans, cams, odom)
    hold_ns = int(round(hold_s * 1e9))
    T_lidar_map = invert(T_map_base @ rig.T_base_lidar)
    board_poses = [{"start_ns": START_STAMP_NS + i * hold_ns, "end_ns": START_STAMP_NS + (i + 1) * hold_ns,
                    "placement": p.to_dict(),
                    "T_map_board": _nested_list(T_map_board),
                    "T_lidar_board": _nested_list(T_lidar_map @ T_map_board)}
                   for i, (p, T_map_board) in enumerate(zip(placements, T_map_boards, strict=True))]
    extra = {"pedestrians": len(world.walkers), "target": board.to_dict(), "board_poses": board_poses}
    return _record(out, config, rig, plan, "calib-sweep", extra, overwrite)


def _record(out: str | Path, config: DriveConfig | SweepConfig, rig: Rig, plan: _Plan, kind: str,
            extra: dict[str, Any], overwrite: bool) -> RecordSummary:
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SimulationError(f"{out}: output exists and is not a folder")
    try:
        with atomic_dir(out, overwrite=overwrite) as tmp:
            counts = _write_recording(tmp, config.format, rig, plan, config.seed, config.compressed, kind)
            _write_truth(tmp, rig, plan, config, kind, extra)
    except OSError as err:
        raise SimulationError(f"{out}: cannot write the output ({err.strerror or err})") from err
    duration = (len(plan.scan_stamps)) / VLP16.rate_hz
    log.info("%s: %s", out, ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    return RecordSummary(out, out / _bag_name(config.format), counts, duration)
