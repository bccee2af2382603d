"""Calibration and intrinsics file formats (the geometry core does not import this module).

Reads ROS ``camera_info`` YAML, OpenCV FileStorage YAML, KITTI object ``calib/*.txt`` and raw
``calib_velo_to_cam.txt`` / ``calib_cam_to_cam.txt``; reads and writes the project's calibration
YAML; emits ROS ``static_transform_publisher`` lines, a URDF joint and a KITTI
``calib_velo_to_cam.txt``. Every error names the file and field and what was expected.
"""

from __future__ import annotations

import datetime as _dt
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from fusionloc import __version__
from fusionloc.atomic import write_text_atomic
from fusionloc.calib.camera import CameraModel, ModelName
from fusionloc.calib.target import TargetBoard
from fusionloc.calib.transforms import invert, make_transform, to_quat_xyzw, validate_transform
from fusionloc.config import read_yaml_mapping
from fusionloc.errors import FormatError, FusionlocError

Array = NDArray[np.float64]
PathLike = str | os.PathLike[str]

# ROS distortion_model names -> our camera model
ROS_DISTORTION_MODELS = {"plumb_bob": "pinhole", "equidistant": "fisheye", "fisheye": "fisheye"}
CALIBRATION_KEYS = ("T_cam_lidar", "translation_m", "quaternion_xyzw", "camera", "score", "uncertainty",
                    "provenance")


@dataclass
class Calibration:
    """A LiDAR-camera calibration: ``T_cam_lidar`` (4,4) maps LiDAR points into the camera optical frame."""

    T_cam_lidar: Array
    camera: CameraModel
    score: float | None = None
    uncertainty: dict[str, Any] | None = None
    provenance: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    lidar_frame: str = "velodyne"
    camera_frame: str = "camera_optical"


# --- small parsing helpers -------------------------------------------------------------------
def _matrix(value: Any, shape: tuple[int, ...], source: str, name: str) -> Array:
    """A float array of ``shape`` from nested lists or a flat list; names the field on failure."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise FormatError(f"{source}: field '{name}' must be numbers, got {value!r}") from err
    if arr.size == int(np.prod(shape)) and arr.shape != shape:
        arr = arr.reshape(shape)
    if arr.shape != shape:
        raise FormatError(f"{source}: field '{name}' must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise FormatError(f"{source}: field '{name}' contains NaN or inf")
    return arr


def _require(data: dict[str, Any], key: str, source: str) -> Any:
    if key not in data:
        raise FormatError(f"{source}: missing field '{key}'")
    return data[key]


def _checked_camera(model: str, width: Any, height: Any, K: Array, dist: Array, source: str) -> CameraModel:
    try:
        return CameraModel(cast(ModelName, model), int(width), int(height), K, dist)  # CameraModel checks it
    except (TypeError, ValueError, OverflowError) as err:
        raise FormatError(f"{source}: image width/height must be integers ({err})") from err
    except FusionlocError as err:
        raise FormatError(f"{source}: {err}") from err


def _checked_transform(T: Array, source: str, name: str) -> Array:
    try:
        return validate_transform(T, name)
    except FusionlocError as err:
        raise FormatError(f"{source}: field {err}") from err


# --- intrinsics ------------------------------------------------------------------------------
def camera_from_ros(width: int, height: int, K9: ArrayLike, D: ArrayLike, distortion_model: str,
                    source: str = "camera_info") -> CameraModel:
    """CameraModel from CameraInfo fields (``K`` row-major 9, ``D``, ``distortion_model``)."""
    model = ROS_DISTORTION_MODELS.get(str(distortion_model).strip().lower())
    if model is None:
        raise FormatError(f"{source}: field 'distortion_model' must be one of "
                          f"{sorted(ROS_DISTORTION_MODELS)}, got {distortion_model!r}")
    K = _matrix(K9, (3, 3), source, "K")
    try:
        dist = np.asarray(D, dtype=np.float64).ravel()
    except (TypeError, ValueError) as err:
        raise FormatError(f"{source}: field 'distortion_coefficients' must be a list of numbers, got {D!r}"[:200]
                          ) from err
    if model == "pinhole" and dist.size == 0:
        dist = np.zeros(5)
    return _checked_camera(model, width, height, K, dist, source)


def read_camera_yaml(path: PathLike) -> CameraModel:
    """Intrinsics from a ROS ``camera_info`` YAML or an OpenCV FileStorage YAML."""
    p = Path(path)
    if not p.is_file():
        raise FormatError(f"{p}: intrinsics file not found")
    head = p.read_text(encoding="utf-8", errors="replace")[:64]
    if head.startswith("%YAML"):
        return _read_opencv_camera(p)
    data = read_yaml_mapping(p)
    cm = _require(data, "camera_matrix", str(p))
    dc = _require(data, "distortion_coefficients", str(p))
    k_data = _require(cm, "data", f"{p}: camera_matrix") if isinstance(cm, dict) else cm
    d_data = dc.get("data") if isinstance(dc, dict) else dc
    return camera_from_ros(_require(data, "image_width", str(p)), _require(data, "image_height", str(p)),
                           k_data, d_data if d_data is not None else [],
                           data.get("distortion_model", "plumb_bob"), str(p))


def _read_opencv_camera(p: Path) -> CameraModel:
    import cv2

    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as err:  # the binding raises SystemError on some malformed YAML
        raise FormatError(f"{p}: not a readable OpenCV FileStorage YAML (OpenCV cannot parse it)") from err
    if not fs.isOpened():
        raise FormatError(f"{p}: not a readable OpenCV FileStorage YAML")
    try:
        def node(*names: str) -> Any:
            for name in names:
                n = fs.getNode(name)
                if not n.empty():
                    return n
            raise FormatError(f"{p}: missing field '{names[0]}'")

        K = node("camera_matrix", "K").mat()
        D = node("distortion_coefficients", "D", "dist_coeffs").mat()
        width = node("image_width").real()
        height = node("image_height").real()
        model_node = fs.getNode("distortion_model")
        model = model_node.string() if not model_node.empty() else "plumb_bob"
    except cv2.error as err:  # a matrix node whose rows x cols disagree with its data, and the like
        reason = str(err).strip().splitlines()[-1][-120:] if str(err).strip() else "OpenCV error"
        raise FormatError(f"{p}: a field is not what OpenCV FileStorage expects ({reason})") from err
    finally:
        fs.release()
    if K is None:
        raise FormatError(f"{p}: field 'camera_matrix' is not a matrix")
    if not (np.isfinite(width) and np.isfinite(height)):
        raise FormatError(f"{p}: fields 'image_width', 'image_height' must be finite, got {width}, {height}")
    return camera_from_ros(int(width), int(height), K, D if D is not None else [], model, str(p))


# --- KITTI -----------------------------------------------------------------------------------
def read_kitti_txt(path: PathLike) -> dict[str, Any]:
    """``key: values`` lines; numeric values become float arrays, others stay text (``calib_time``)."""
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except OSError as err:
        raise FormatError(f"{p}: cannot read ({err.strerror})") from err
    except UnicodeDecodeError as err:
        raise FormatError(f"{p}: not a UTF-8 text file of 'key: values' lines") from err
    out: dict[str, Any] = {}
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            continue
        key, sep, value = line.partition(":")  # first colon only: calib_time holds colons
        if not sep:
            raise FormatError(f"{p}:{lineno}: expected 'key: values', got {line[:40]!r}")
        try:
            out[key.strip()] = np.array([float(v) for v in value.split()])
        except ValueError:
            out[key.strip()] = value.strip()
    return out


def _kitti_field(data: dict[str, Any], key: str, shape: tuple[int, ...], source: str) -> Array:
    value = _require(data, key, source)
    if isinstance(value, str):
        raise FormatError(f"{source}: field '{key}' must be numbers, got {value[:40]!r}")
    return _matrix(value, shape, source, key)


def kitti_T_cam_lidar(P2: Array, R0_rect: Array, T_cam0_velo: Array) -> Array:
    """Camera-2 rectified frame from velodyne: ``[I | K^-1 P2[:,3]] @ R0_rect @ Tr_velo_to_cam``."""
    K = P2[:, :3]
    T_rect2_rect0 = make_transform(np.eye(3), np.linalg.solve(K, P2[:, 3]))
    R0 = make_transform(R0_rect, np.zeros(3))
    return T_rect2_rect0 @ R0 @ T_cam0_velo


def read_kitti_object_calib(path: PathLike, width: int, height: int) -> tuple[CameraModel, Array]:
    """(camera of image_2, ``T_cam_lidar``) from a KITTI object ``calib/*.txt`` (image size given)."""
    src = str(path)
    data = read_kitti_txt(path)
    P2 = _kitti_field(data, "P2", (3, 4), src)
    R0 = _kitti_field(data, "R0_rect", (3, 3), src)
    Tr = np.vstack([_kitti_field(data, "Tr_velo_to_cam", (3, 4), src), [0.0, 0.0, 0.0, 1.0]])
    _checked_transform(Tr, src, "Tr_velo_to_cam")
    camera = _checked_camera("pinhole", width, height, P2[:, :3].copy(), np.zeros(5), src)
    return camera, _checked_transform(kitti_T_cam_lidar(P2, R0, Tr), src, "T_cam_lidar")


def read_kitti_raw_calib(velo_to_cam: PathLike, cam_to_cam: PathLike, camera_index: int = 2
                         ) -> tuple[CameraModel, Array]:
    """(rectified camera ``camera_index``, ``T_cam_lidar``) from raw-sequence calibration files."""
    v_src, c_src = str(velo_to_cam), str(cam_to_cam)
    v = read_kitti_txt(velo_to_cam)
    c = read_kitti_txt(cam_to_cam)
    T_cam0_velo = make_transform(_kitti_field(v, "R", (3, 3), v_src), _kitti_field(v, "T", (3,), v_src))
    _checked_transform(T_cam0_velo, v_src, "R")
    P = _kitti_field(c, f"P_rect_{camera_index:02d}", (3, 4), c_src)
    R0 = _kitti_field(c, "R_rect_00", (3, 3), c_src)
    size = _kitti_field(c, f"S_rect_{camera_index:02d}", (2,), c_src)
    camera = _checked_camera("pinhole", round(size[0]), round(size[1]), P[:, :3].copy(), np.zeros(5), c_src)
    return camera, _checked_transform(kitti_T_cam_lidar(P, R0, T_cam0_velo), c_src, "T_cam_lidar")


# --- the project's calibration YAML ----------------------------------------------------------
def calibration_to_dict(calib: Calibration) -> dict[str, Any]:
    T = validate_transform(calib.T_cam_lidar, "T_cam_lidar")
    cam = calib.camera
    data: dict[str, Any] = {
        "T_cam_lidar": [[float(v) for v in row] for row in T],
        "translation_m": [float(v) for v in T[:3, 3]],
        "quaternion_xyzw": [float(v) for v in to_quat_xyzw(T)],
        "frames": {"lidar": calib.lidar_frame, "camera": calib.camera_frame},
        "camera": {
            "model": cam.model,
            "width": cam.width,
            "height": cam.height,
            "K": [[float(v) for v in row] for row in cam.K],
            "distortion": [float(v) for v in cam.distortion],
        },
    }
    if calib.score is not None:
        data["score"] = float(calib.score)
    if calib.uncertainty is not None:
        data["uncertainty"] = calib.uncertainty
    data["provenance"] = calib.provenance if calib.provenance is not None else default_provenance()
    for key, value in calib.extra.items():
        if key in data:
            raise FormatError(f"calibration extra field '{key}' would overwrite a standard field")
        data[key] = value
    return data


def default_provenance(inputs: list[str] | None = None) -> dict[str, Any]:
    return {
        "tool": "fusionloc",
        "version": __version__,
        "inputs": list(inputs or []),
        "date": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
    }


def calibration_from_dict(data: dict[str, Any], source: str = "calibration") -> Calibration:
    T = _checked_transform(_matrix(_require(data, "T_cam_lidar", source), (4, 4), source, "T_cam_lidar"),
                           source, "T_cam_lidar")
    t = _matrix(_require(data, "translation_m", source), (3,), source, "translation_m")
    if np.abs(t - T[:3, 3]).max() > 1e-6:
        raise FormatError(f"{source}: field 'translation_m' disagrees with T_cam_lidar")
    q = _matrix(_require(data, "quaternion_xyzw", source), (4,), source, "quaternion_xyzw")
    if np.linalg.norm(q) < 1e-9:
        raise FormatError(f"{source}: field 'quaternion_xyzw' is zero")
    R_q = Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()
    if np.abs(R_q - T[:3, :3]).max() > 1e-5:
        raise FormatError(f"{source}: field 'quaternion_xyzw' disagrees with T_cam_lidar")
    cam = _require(data, "camera", source)
    if not isinstance(cam, dict):
        raise FormatError(f"{source}: field 'camera' must be a mapping")
    csrc = f"{source}: camera"
    K = _matrix(_require(cam, "K", csrc), (3, 3), source, "camera.K")
    distortion = _require(cam, "distortion", csrc)
    if not (isinstance(distortion, list) and all(isinstance(v, (int, float)) for v in distortion)):
        raise FormatError(f"{source}: field 'camera.distortion' must be a list of numbers, got {distortion!r}")
    camera = _checked_camera(str(_require(cam, "model", csrc)), _require(cam, "width", csrc),
                             _require(cam, "height", csrc), K, np.asarray(distortion, dtype=np.float64), source)
    frames = data.get("frames") or {}
    score = data.get("score")
    if not isinstance(frames, dict) or not (score is None or isinstance(score, (int, float))):
        raise FormatError(f"{source}: field 'frames' must be a mapping and 'score' a number")
    extra = {k: v for k, v in data.items() if k not in CALIBRATION_KEYS and k != "frames"}
    return Calibration(T, camera, None if score is None else float(score), data.get("uncertainty"),
                       data.get("provenance"), extra, str(frames.get("lidar", "velodyne")),
                       str(frames.get("camera", "camera_optical")))


KITTI_RAW_VELO_TO_CAM = "calib_velo_to_cam.txt"
KITTI_RAW_CAM_TO_CAM = "calib_cam_to_cam.txt"


def kitti_raw_pair(path: PathLike) -> tuple[Path, Path] | None:
    """(velo_to_cam, cam_to_cam) when ``path`` is either file of a KITTI raw calibration, or a
    folder holding both; None for anything else. The partner must lie beside the file."""
    p = Path(path)
    folder = p if p.is_dir() else p.parent
    if not p.is_dir() and p.name not in (KITTI_RAW_VELO_TO_CAM, KITTI_RAW_CAM_TO_CAM):
        return None
    pair = (folder / KITTI_RAW_VELO_TO_CAM, folder / KITTI_RAW_CAM_TO_CAM)
    missing = [q for q in pair if not q.is_file()]
    if p.is_dir() and len(missing) == 2:
        return None
    if missing:
        raise FormatError(f"{missing[0]}: missing; a KITTI raw calibration is the pair {KITTI_RAW_VELO_TO_CAM} + "
                          f"{KITTI_RAW_CAM_TO_CAM} in one folder")
    return pair


def read_calibration(path: PathLike, image_size: tuple[int, int] | None = None) -> Calibration:
    """Read our calibration YAML, a KITTI raw ``calib_velo_to_cam.txt`` (with ``calib_cam_to_cam.txt``
    beside it; camera 2 rectified), or a KITTI object calib txt (then ``image_size`` (w, h) is required)."""
    p = Path(path)
    if not p.is_file():
        raise FormatError(f"{p}: calibration file not found")
    raw_pair = kitti_raw_pair(p)
    if raw_pair is not None:
        camera, T = read_kitti_raw_calib(*raw_pair)
        return Calibration(T, camera, provenance={"source": [str(q) for q in raw_pair], "format": "kitti-raw"})
    if p.suffix == ".txt":
        if image_size is None:
            raise FormatError(f"{p}: a KITTI calibration needs the image size (not stored in the file)")
        camera, T = read_kitti_object_calib(p, *image_size)
        return Calibration(T, camera, provenance={"source": str(p), "format": "kitti-object"})
    return calibration_from_dict(read_yaml_mapping(p), str(p))


def write_calibration(path: PathLike, calib: Calibration) -> None:
    """Write the calibration YAML atomically."""
    text = yaml.safe_dump(calibration_to_dict(calib), sort_keys=False, default_flow_style=None)
    write_text_atomic(path, text)


def read_target(path: PathLike) -> TargetBoard:
    """Board geometry YAML: the :class:`TargetBoard` fields at the top level or under ``target``."""
    data = read_yaml_mapping(path)
    if isinstance(data.get("target"), dict):
        data = data["target"]
    return TargetBoard.from_dict(data, str(path))


# --- exports ---------------------------------------------------------------------------------
def format_ros_static_tf(calib: Calibration) -> str:
    """ROS 1 and ROS 2 ``static_transform_publisher`` commands publishing the camera in the LiDAR frame."""
    T_lidar_cam = invert(calib.T_cam_lidar)
    x, y, z = T_lidar_cam[:3, 3]
    qx, qy, qz, qw = to_quat_xyzw(T_lidar_cam)
    parent, child = calib.lidar_frame, calib.camera_frame
    nums = f"{x:.6f} {y:.6f} {z:.6f} {qx:.9f} {qy:.9f} {qz:.9f} {qw:.9f}"
    ros2 = (f"ros2 run tf2_ros static_transform_publisher --x {x:.6f} --y {y:.6f} --z {z:.6f} "
            f"--qx {qx:.9f} --qy {qy:.9f} --qz {qz:.9f} --qw {qw:.9f} --frame-id {parent} --child-frame-id {child}")
    return (f"# ROS 1: parent {parent} -> child {child} (x y z qx qy qz qw)\n"
            f"rosrun tf2_ros static_transform_publisher {nums} {parent} {child}\n"
            f"# ROS 2\n{ros2}\n")


def format_urdf_joint(calib: Calibration, joint_name: str = "lidar_to_camera") -> str:
    """A fixed URDF joint placing the camera optical frame in the LiDAR frame (rpy = fixed-axis XYZ)."""
    T_lidar_cam = invert(calib.T_cam_lidar)
    roll, pitch, yaw = Rotation.from_matrix(T_lidar_cam[:3, :3]).as_euler("xyz")
    x, y, z = T_lidar_cam[:3, 3]
    return (f'<joint name="{joint_name}" type="fixed">\n'
            f'  <parent link="{calib.lidar_frame}"/>\n'
            f'  <child link="{calib.camera_frame}"/>\n'
            f'  <origin xyz="{x:.6f} {y:.6f} {z:.6f}" rpy="{roll:.9f} {pitch:.9f} {yaw:.9f}"/>\n'
            f"</joint>\n")


def format_kitti_velo_to_cam(calib: Calibration) -> str:
    """KITTI raw ``calib_velo_to_cam.txt`` (R, T of ``T_cam_lidar``; the camera is ours, not cam0)."""
    T = calib.T_cam_lidar
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%d-%b-%Y %H:%M:%S")
    R = " ".join(f"{v:.12e}" for v in T[:3, :3].ravel())
    t = " ".join(f"{v:.12e}" for v in T[:3, 3])
    return f"calib_time: {stamp}\nR: {R}\nT: {t}\ndelta_f: 0 0\ndelta_c: 0 0\n"
