"""sim-rig drive -> build-dataset: poses match gt.tum, range pixels match the recorded scans."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from range_reference import brute_force_mm

from fusionloc.calib.formats import read_calibration
from fusionloc.calib.transforms import transform_error
from fusionloc.dataset.bagread import Bag, header_stamp_ns
from fusionloc.dataset.layout import read_dataset_yaml, read_manifest
from fusionloc.dataset.tum import read_tum
from fusionloc.tools import build_dataset

SIZE = (80, 60)


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    from fusionloc.sim.record import DriveConfig, record_drive

    out = tmp_path_factory.mktemp("sim") / "drive"
    summary = record_drive(out, DriveConfig(frames=5, resolution=(160, 120)))
    return out, summary


def _scans(bag_path):
    """Header stamp -> raw x, y, z of every scan, decoded the plain numpy way (not the decoder under test)."""
    out = {}
    with Bag(bag_path) as bag:
        for conn, _, raw in bag.messages(["/velodyne_points"]):
            msg = bag.deserialize(raw, conn.msgtype)
            offsets = {f.name: f.offset for f in msg.fields}
            data = np.asarray(msg.data, dtype=np.uint8).reshape(-1, msg.point_step)
            xyz = np.stack([data[:, offsets[n]:offsets[n] + 4].copy().view("<f4").ravel() for n in "xyz"], 1)
            out[header_stamp_ns(raw, bag.is_ros2)] = xyz[np.isfinite(xyz).all(1)].astype(np.float64)
    return out


def test_simrig_drive_round_trip(drive, tmp_path):
    out_dir, summary = drive
    dataset = tmp_path / "ds"
    assert build_dataset.main([str(summary.bag), "-o", str(dataset), "--split", "train", "--calib",
                               str(out_dir / "truth.yaml"), "--pose-topic", "/odom", "--size",
                               f"{SIZE[0]}x{SIZE[1]}", "--workers", "0", "--no-progress"]) == 0
    manifest = read_manifest(dataset, "train")
    stamps, _ = read_tum(dataset / "train" / "poses.tum")
    gt_stamps, gt_T = read_tum(out_dir / "gt.tum")
    assert len(manifest) == summary.counts["/velodyne_points"] == 5
    at = np.searchsorted(gt_stamps, stamps)
    np.testing.assert_array_equal(gt_stamps[at], stamps)  # samples sit at camera stamps
    for got, true in zip(manifest.T_world_cam, gt_T[at], strict=True):
        deg, m = transform_error(got, true)
        assert m <= 1e-3 and deg <= 0.01
    calib = read_calibration(out_dir / "truth.yaml")
    scans = _scans(summary.bag)
    scan_stamps = np.array(sorted(scans))
    for stamp, path in zip(stamps, manifest.range_paths, strict=True):
        scan = scans[int(scan_stamps[np.argmin(np.abs(scan_stamps - stamp))])]
        want = brute_force_mm(scan, calib.T_cam_lidar, calib.camera, SIZE)
        got = cv2.imread(str(dataset / path), cv2.IMREAD_UNCHANGED).astype(np.int64)
        np.testing.assert_array_equal(got > 0, want > 0)
        assert np.abs(got - want).max() <= 1 and (got > 0).sum() > 100
    bag_info = read_dataset_yaml(dataset)["splits"]["train"]["bags"][0]
    assert bag_info["body_frame"] == "base_link" and bag_info["T_body_lidar_source"] == "/tf_static"


def test_simrig_deskew_and_export_poses(drive, tmp_path):
    from fusionloc.tools import export_poses

    out_dir, summary = drive
    assert export_poses.main([str(summary.bag), "--topic", "/odom", "-o", str(tmp_path / "odom.tum")]) == 0
    stamps, T = read_tum(tmp_path / "odom.tum")
    assert len(stamps) == summary.counts["/odom"] and np.all(np.diff(stamps) > 0)
    dataset = tmp_path / "ds"
    assert build_dataset.main([str(summary.bag), "-o", str(dataset), "--split", "train", "--calib",
                               str(out_dir / "truth.yaml"), "--poses", str(tmp_path / "odom.tum"), "--pose-frame",
                               "base_link", "--deskew", "--size", f"{SIZE[0]}x{SIZE[1]}", "--workers", "0",
                               "--no-progress"]) == 0
    gt_stamps, gt_T = read_tum(out_dir / "gt.tum")
    manifest = read_manifest(dataset, "train")
    img_stamps, _ = read_tum(dataset / "train" / "poses.tum")
    for got, true in zip(manifest.T_world_cam, gt_T[np.searchsorted(gt_stamps, img_stamps)], strict=True):
        deg, m = transform_error(got, true)
        assert m <= 1e-3 and deg <= 0.01
