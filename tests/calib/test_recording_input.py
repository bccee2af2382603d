"""Calibration inputs: KITTI folders (object and raw calibration), broken scans, unknown layouts."""

import shutil

import numpy as np
import pytest

from fusionloc.calib.formats import read_calibration, read_kitti_object_calib
from fusionloc.dataset.recording import InputOptions, load_recording
from fusionloc.errors import FormatError, InputError
from fusionloc.tools.calib_lidar_cam import main


@pytest.fixture(scope="module")
def raw_format_dir(shared_data):
    path = shared_data / "kitti" / "raw-format"
    if not (path / "calib" / "calib_velo_to_cam.txt").is_file():
        pytest.skip(f"{path}: KITTI raw-format frame not available")
    return path


def test_kitti_folder_with_raw_calibration(raw_format_dir, kitti_dir):
    recording = load_recording(raw_format_dir, progress=False)
    camera, T_object = read_kitti_object_calib(kitti_dir / "calib" / "000001.txt", 1242, 375)
    # the data README: numerically the same extrinsic as training frames 1-5
    np.testing.assert_allclose(recording.T_cam_lidar_init, T_object, atol=1e-6)
    np.testing.assert_allclose(recording.camera.K, camera.K, atol=1e-3)
    assert recording.camera.size == (1242, 375) and len(recording.scans) == 1


@pytest.mark.parametrize("name", ["calib_velo_to_cam.txt", "calib_cam_to_cam.txt"])
def test_init_from_raw_calibration_files(raw_format_dir, name):
    calib = read_calibration(raw_format_dir / "calib" / name)
    recording = load_recording(raw_format_dir, progress=False)
    np.testing.assert_allclose(calib.T_cam_lidar, recording.T_cam_lidar_init, atol=1e-12)
    assert calib.provenance["format"] == "kitti-raw"


def test_raw_calibration_without_its_partner_names_it(raw_format_dir, tmp_path):
    shutil.copy(raw_format_dir / "calib" / "calib_velo_to_cam.txt", tmp_path)
    with pytest.raises(FormatError, match=r"calib_cam_to_cam.txt: missing; a KITTI raw calibration is the pair"):
        read_calibration(tmp_path / "calib_velo_to_cam.txt")


def kitti_copy(src, dst, stem):
    for sub, ext in (("velodyne", "bin"), ("image_2", "png"), ("calib", "txt")):
        (dst / sub).mkdir(parents=True, exist_ok=True)
        shutil.copy(src / sub / f"{stem}.{ext}", dst / sub)


def test_scan_of_a_partial_record_is_refused(kitti_dir, tmp_path):
    kitti_copy(kitti_dir, tmp_path, "000001")
    scan = tmp_path / "velodyne" / "000001.bin"
    scan.write_bytes(scan.read_bytes()[:-8])  # two float32 short of the last record: still whole floats
    with pytest.raises(FormatError, match=r"000001.bin: \d+ bytes is not a whole number of x y z reflectance records"):
        load_recording(tmp_path, progress=False)


def test_loose_kitti_files_name_the_accepted_layouts(kitti_dir, tmp_path, capsys):
    for sub, ext in (("velodyne", "bin"), ("image_2", "png"), ("calib", "txt")):
        shutil.copy(kitti_dir / sub / f"000001.{ext}", tmp_path)
    with pytest.raises(InputError, match=r"velodyne/ image_2/ calib/"):
        load_recording(tmp_path, InputOptions(), progress=False)
    assert main([str(tmp_path), "-o", str(tmp_path / "c.yaml"), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "rosbag2 folder" in err and "KITTI folder" in err
