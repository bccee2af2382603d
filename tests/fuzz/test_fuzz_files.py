"""Fuzz the readers of files from outside: the calibration YAML, ROS camera_info and OpenCV YAML,
KITTI calib txt and .bin, TUM, the Cambridge manifest, dataset.yaml and a run's config.yaml.

Inputs are near-valid documents with one to three fields deleted or replaced, arbitrary text and
arbitrary bytes. Each gives its documented result or a one-line FusionlocError."""

from __future__ import annotations

import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from fuzzkit import FUZZ, YAML_VALUES, failed, mutated, outcome
from hypothesis import given
from hypothesis import strategies as st

from fusionloc.calib.camera import CameraModel, pinhole
from fusionloc.calib.formats import (
    Calibration,
    calibration_to_dict,
    read_calibration,
    read_camera_yaml,
    read_kitti_object_calib,
    read_kitti_raw_calib,
)
from fusionloc.calib.transforms import from_rotvec
from fusionloc.dataset.layout import read_dataset_yaml, read_manifest, stored_frames, write_manifest
from fusionloc.dataset.metadata import camera_dict, check_compatible
from fusionloc.dataset.recording import InputOptions, load_kitti
from fusionloc.dataset.summary import format_summary
from fusionloc.dataset.tum import read_tum
from fusionloc.reloc.data import RANGE_ENCODINGS
from fusionloc.reloc.run_config import TrainConfig, read_config

CAMERA = pinhole(64, 48, 50.0, 51.0, 31.5, 23.5, (-0.1, 0.01, 0.001, -0.001, 0.0))
T = from_rotvec([0.1, -0.2, 0.05], [0.1, -0.3, -0.05])
CALIB = Calibration(T, CAMERA)
FOLDER = Path(tempfile.mkdtemp(prefix="fusionloc-fuzz-"))


def _text(doc):
    return yaml.dump(doc, Dumper=getattr(yaml, "CSafeDumper", yaml.SafeDumper), sort_keys=False)


def documents(template):
    """Text of near-valid documents, arbitrary YAML values, arbitrary text, and arbitrary bytes."""
    return st.one_of(mutated(template).map(_text), YAML_VALUES.map(_text), st.text(max_size=200),
                     st.binary(max_size=200))


def _write(name, content):
    path = FOLDER / name
    if path.is_dir():
        raise AssertionError(path)
    (path.write_bytes if isinstance(content, bytes) else path.write_text)(content)
    return path


def _camera_ok(camera):
    assert isinstance(camera, CameraModel) and camera.width > 0 and camera.height > 0
    assert np.isfinite(camera.K).all() and np.isfinite(camera.distortion).all()


@FUZZ
@given(documents(calibration_to_dict(CALIB)))
def test_calibration_yaml(content):
    result = outcome("calibration YAML", read_calibration, _write("calib.yaml", content))
    if not failed(result):
        _camera_ok(result.camera)
        R = result.T_cam_lidar[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.isfinite(result.T_cam_lidar).all()


ROS_CAMERA_INFO = {"image_width": 64, "image_height": 48, "camera_name": "cam",
                   "camera_matrix": {"rows": 3, "cols": 3, "data": CAMERA.K.ravel().tolist()},
                   "distortion_model": "plumb_bob",
                   "distortion_coefficients": {"rows": 1, "cols": 5, "data": CAMERA.distortion.tolist()},
                   "rectification_matrix": {"rows": 3, "cols": 3, "data": np.eye(3).ravel().tolist()}}


def _ros_camera(content, reader="ROS camera_info YAML"):
    result = outcome(reader, read_camera_yaml, _write("camera_info.yaml", content))
    if not failed(result):
        _camera_ok(result)


@FUZZ
@given(documents(ROS_CAMERA_INFO))
def test_ros_camera_info_yaml(content):
    _ros_camera(content)


@FUZZ
@given(st.sampled_from(["", "x", ["a"], [[1, 2], [3]], {"data": "k1"}, {"data": [None]}]))
def test_ros_camera_info_yaml_bad_distortion(value):
    _ros_camera(_text({**ROS_CAMERA_INFO, "distortion_coefficients": value}), "ROS camera_info YAML, bad D")


def _opencv_yaml(values):
    width, height, k, d, model = values
    return ("%YAML:1.0\n---\n"
            f"image_width: {width}\nimage_height: {height}\n"
            f"camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ {', '.join(k)} ]\n"
            f"distortion_model: {model}\n"
            f"distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: {len(d)}\n   dt: d\n"
            f"   data: [ {', '.join(d)} ]\n")


TOKENS = st.sampled_from(["1", "0", "-1", "640", "1e308", "1e999", ".nan", "nan", "x", "", "[", "]", ":", "{"]) | \
    st.floats().map(repr)
OPENCV_YAML = st.tuples(TOKENS, TOKENS, st.lists(TOKENS, min_size=0, max_size=10), st.lists(TOKENS, max_size=6),
                        st.sampled_from(["plumb_bob", "equidistant", "rational_polynomial", ""])).map(_opencv_yaml)


@FUZZ
@given(st.one_of(OPENCV_YAML, st.text(max_size=120).map(lambda t: "%YAML:1.0\n" + t),
                 st.binary(max_size=120).map(lambda b: b"%YAML:1.0\n" + b)))
def test_opencv_camera_yaml(content):
    result = outcome("OpenCV YAML", read_camera_yaml, _write("opencv.yaml", content))
    if not failed(result):
        _camera_ok(result)


def _kitti_lines(rows):
    return "".join(f"{key}:{' ' if values else ''}{' '.join(values)}\n" for key, values in rows)


def _numbers(n):
    return st.lists(TOKENS, min_size=n, max_size=n) | st.lists(TOKENS, max_size=14)


KITTI_OBJECT_KEYS = {"P0": 12, "P1": 12, "P2": 12, "P3": 12, "R0_rect": 9, "Tr_velo_to_cam": 12, "Tr_imu_to_velo": 12}
VALID_OBJECT = [("P2", ["721.5", "0", "609.5", "44.9", "0", "721.5", "172.8", "0.2", "0", "0", "1", "0.003"]),
                ("R0_rect", ["1", "0", "0", "0", "1", "0", "0", "0", "1"]),
                ("Tr_velo_to_cam", ["0", "-1", "0", "0", "0", "0", "-1", "-0.08", "1", "0", "0", "-0.27"])]


def kitti_texts(keys):
    rows = st.lists(st.sampled_from(sorted(keys)).flatmap(lambda k: st.tuples(st.just(k), _numbers(keys[k]))),
                    max_size=8)
    return st.one_of(rows.map(_kitti_lines), st.text(max_size=200))


NOT_UTF8 = st.binary(min_size=1, max_size=120).filter(lambda b: not _is_utf8(b))


def _is_utf8(data):
    try:
        data.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


@FUZZ
@given(st.one_of(kitti_texts(KITTI_OBJECT_KEYS),
                 st.tuples(st.integers(0, 2), st.integers(0, 11), TOKENS).map(
                     lambda t: _kitti_lines([(k, [t[2] if (i, j) == t[:2] else v for j, v in enumerate(vals)])
                                             for i, (k, vals) in enumerate(VALID_OBJECT)]))),
       st.integers(-1, 2000), st.integers(-1, 2000))
def test_kitti_object_calib(content, width, height):
    _kitti_object(content, width, height)


def _kitti_object(content, width, height, reader="KITTI object calib"):
    result = outcome(reader, read_kitti_object_calib, _write("000000.txt", content), width, height)
    if not failed(result):
        camera, T_cam_lidar = result
        _camera_ok(camera)
        assert np.isfinite(T_cam_lidar).all()


@FUZZ
@given(NOT_UTF8)
def test_kitti_object_calib_bytes(content):
    _kitti_object(content, 64, 48, "KITTI object calib, not UTF-8")


KITTI_VELO = {"calib_time": 0, "R": 9, "T": 3, "delta_f": 2, "delta_c": 2}
KITTI_CAM = {"S_rect_02": 2, "P_rect_02": 12, "R_rect_00": 9, "K_02": 9, "D_02": 5}


@FUZZ
@given(kitti_texts(KITTI_VELO), kitti_texts(KITTI_CAM))
def test_kitti_raw_calib(velo, cam):
    _kitti_raw(velo, cam)


@FUZZ
@given(NOT_UTF8)
def test_kitti_raw_calib_bytes(cam):
    _kitti_raw(_kitti_lines([("R", ["1", "0", "0", "0", "1", "0", "0", "0", "1"]), ("T", ["0", "0", "0"])]), cam,
               "KITTI raw calib, not UTF-8")


def _kitti_raw(velo, cam, reader="KITTI raw calib"):
    result = outcome(reader, read_kitti_raw_calib, _write("calib_velo_to_cam.txt", velo),
                     _write("calib_cam_to_cam.txt", cam))
    if not failed(result):
        camera, T_cam_lidar = result
        _camera_ok(camera)
        assert np.isfinite(T_cam_lidar).all()


def _kitti_folder():
    root = FOLDER / "kitti"
    for sub in ("velodyne", "image_2", "calib"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(root / "image_2" / "000000.png"), np.full((48, 64, 3), 128, np.uint8))
    (root / "calib" / "000000.txt").write_text(_kitti_lines(VALID_OBJECT))
    return root


@FUZZ
@given(st.binary(max_size=200) | st.integers(1, 12).flatmap(
    lambda n: st.lists(st.floats(width=32), min_size=4 * n, max_size=4 * n).map(
        lambda v: np.asarray(v, np.float32).tobytes())))
def test_kitti_bin(content):
    root = _kitti_folder()
    (root / "velodyne" / "000000.bin").write_bytes(content)
    result = outcome("KITTI .bin", load_kitti, root, InputOptions(), progress=False)
    if not failed(result):
        assert len(content) % 16 == 0, f"a .bin of {len(content)} bytes (not whole 16-byte records) was accepted"
        assert len(result.scans) == 1


TUM_LINE = st.tuples(st.sampled_from(["1.5", "0", "-3", "1e9", "12.000000001", "x", "nan"]),
                     st.lists(TOKENS, min_size=7, max_size=7) | st.lists(TOKENS, max_size=9)).map(
    lambda t: " ".join([t[0], *t[1]]))
VALID_TUM = st.tuples(st.floats(0, 1e6), st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3),
                      st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1)).map(
    lambda t: " ".join(f"{v!r}" for v in [t[0], *t[1], *(np.asarray(t[2]) / np.linalg.norm(t[2]))]))
TUM_TEXT = st.lists(st.one_of(TUM_LINE, VALID_TUM, st.sampled_from(["", "# comment", "  "]), st.text(max_size=20)),
                    max_size=6).map("\n".join)


@FUZZ
@given(st.one_of(TUM_TEXT, st.binary(max_size=100)))
def test_tum(content):
    result = outcome("TUM", read_tum, _write("poses.tum", content))
    if not failed(result):
        stamps, poses = result
        assert stamps.dtype == np.int64 and poses.shape == (len(stamps), 4, 4) and len(stamps) > 0
        assert np.isfinite(poses).all()


MANIFEST_LINE = st.tuples(st.sampled_from(["train/rgb/000000.png", "x.png", "", "a b"]),
                          st.lists(TOKENS, min_size=7, max_size=7) | st.lists(TOKENS, max_size=9)).map(
    lambda t: " ".join([t[0], *t[1]]))


@FUZZ
@given(st.one_of(st.lists(st.one_of(MANIFEST_LINE, st.text(max_size=30)), max_size=7).map("\n".join),
                 st.binary(max_size=100)))
def test_manifest(content):
    _write("dataset_fuzz.txt", content)
    result = outcome("Cambridge manifest", read_manifest, FOLDER, "fuzz")
    if not failed(result):
        assert len(result) > 0 and result.T_world_cam.shape == (len(result), 4, 4)
        assert np.isfinite(result.T_world_cam).all()


DATASET_YAML = {"fusionloc_dataset": 1, "stored_size": [32, 24], "range": {"mode": "euclidean", "unit": "mm"},
                "calibration": {"source": "calib.yaml", **calibration_to_dict(CALIB)},
                "camera": {"source": "/info topic", "intrinsics": camera_dict(CAMERA)},
                "splits": {"train": {"frames": 2, "skipped": {"empty_scan": 1}}}}


def _dataset_root():
    root = FOLDER / "dataset"
    if not (root / "dataset_train.txt").is_file():
        write_manifest(root, "train", ["train/rgb/000000.png", "train/rgb/000001.png"], np.stack([np.eye(4)] * 2))
    return root


def _read_dataset(root):
    data = read_dataset_yaml(root)
    frames = stored_frames(data, str(root / "dataset.yaml"))
    check_compatible(data, CALIB, CAMERA, (32, 24), root, "test1")
    return data, frames, format_summary(root)


@FUZZ
@given(documents(DATASET_YAML))
def test_dataset_yaml(content):
    root = _dataset_root()
    path = root / "dataset.yaml"
    (path.write_bytes if isinstance(content, bytes) else path.write_text)(content)
    result = outcome("dataset.yaml", _read_dataset, root)
    if not failed(result):
        _, frames, summary = result
        assert frames is None or (len(frames["size_wh"]) == 2 and frames["range_mode"] in ("euclidean", "z"))
        assert summary.startswith("split")


def _read_run_config(path):
    return TrainConfig.from_dict(read_config(path), str(path)).validate()


RUN_CONFIG = {**TrainConfig(dataset="/data/ds", run_dir="/runs/r").to_dict(), "val_split": "val"}
UNCHECKED = ("dropout", "dropout_aux", "weight_decay")


@FUZZ
@given(documents(RUN_CONFIG))
def test_run_config_yaml(content):
    _run_config(content)


@FUZZ
@given(st.sampled_from(UNCHECKED), st.sampled_from([1.0, 5.0, -1.0, float("nan")]))
def test_run_config_yaml_unchecked_fields(key, value):
    _run_config(_text({**RUN_CONFIG, key: value}), "run config.yaml, unchecked fields")


def _run_config(content, reader="run config.yaml"):
    result = outcome(reader, _read_run_config, _write("config.yaml", content))
    if not failed(result):
        assert isinstance(result, TrainConfig) and result.dataset and result.run_dir
        for name in ("lr", "beta", "weight_decay", "dropout", "dropout_aux", "color_jitter", "rgb_dropout", "shadows"):
            value = getattr(result, name)
            assert np.isfinite(value) and value >= 0, f"{name}: {value!r} accepted"
        assert 0 <= result.dropout < 1 and 0 <= result.dropout_aux < 1
        assert result.range_encoding in RANGE_ENCODINGS, f"range_encoding: {result.range_encoding!r} accepted"


@pytest.mark.parametrize("size", [".inf", ".nan"])   # found by make fuzz after 9 409 inputs
def test_opencv_camera_yaml_infinite_size(size):
    content = _opencv_yaml((size, "48", ["50", "0", "31.5", "0", "51", "23.5", "0", "0", "1"], ["0"] * 5, "plumb_bob"))
    result = outcome("OpenCV YAML, infinite size", read_camera_yaml, _write("opencv.yaml", content))
    assert failed(result)
