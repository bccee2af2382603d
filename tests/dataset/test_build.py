"""build-dataset end to end: synthetic drives with exact ground truth, safety rules and bad input."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest
import yaml
from range_reference import brute_force_mm

from fusionloc.calib.camera import pinhole
from fusionloc.calib.transforms import invert, transform_error
from fusionloc.dataset import render as render_module
from fusionloc.dataset.bagwrite import BagWriter
from fusionloc.dataset.layout import read_dataset_yaml, read_manifest
from fusionloc.dataset.tum import read_tum, write_tum
from fusionloc.sim.synth_drive import T0_NS, scan_points, write_calibration_yaml, write_drive_bag
from fusionloc.tools import build_dataset

SIZE = (80, 60)


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    root = tmp_path_factory.mktemp("drive")
    truth = write_drive_bag(root / "drive.bag", "ros1", scans=8, sweep_s=0.0)
    write_calibration_yaml(root / "calib.yaml", truth)
    return root, truth


def _build(bag, out, split="train", calib=None, *extra):
    args = [str(bag), "-o", str(out), "--split", split, "--calib", str(calib), "--size", f"{SIZE[0]}x{SIZE[1]}",
            "--no-progress", "--workers", "0", *extra]
    if "--poses" not in extra and "--pose-topic" not in extra:
        args += ["--pose-topic", "/odom"]
    return build_dataset.main(args)


def _scan_in_lidar(truth, stamp_ns):
    k = int(np.argmin(np.abs(truth.scan_stamps_ns - stamp_ns)))
    pts = scan_points(truth, k, 0.0, np.random.default_rng(0))
    return np.stack([pts["x"], pts["y"], pts["z"]], 1).astype(np.float64)


def test_round_trip_poses_and_range(drive, tmp_path, capsys):
    root, truth = drive
    out = tmp_path / "ds"
    assert _build(root / "drive.bag", out, "train", root / "calib.yaml") == 0
    assert "8 frames" in capsys.readouterr().out
    manifest = read_manifest(out, "train")
    stamps, T_tum = read_tum(out / "train" / "poses.tum")
    assert len(manifest) == 8 and len(stamps) == 8
    assert manifest.rgb_paths[0] == "train/rgb/000000.png"
    np.testing.assert_allclose(T_tum, manifest.T_world_cam, atol=1e-5)
    want = truth.T_world_cam(stamps)
    for got, true in zip(manifest.T_world_cam, want, strict=True):
        deg, m = transform_error(got, true)
        assert m <= 1e-3 and deg <= 0.01
    # every image stamp is the nearest image to its scan
    assert np.all(np.isin(stamps, truth.image_stamps_ns))
    for stamp, rgb_path in zip(stamps, manifest.rgb_paths, strict=True):
        rng_png = cv2.imread(str(out / rgb_path.replace("/rgb/", "/range/")), cv2.IMREAD_UNCHANGED)
        assert rng_png.dtype == np.uint16 and rng_png.shape == (SIZE[1], SIZE[0])
        expected = brute_force_mm(_scan_in_lidar(truth, stamp), truth.T_cam_lidar, truth.camera, SIZE)
        np.testing.assert_array_equal(rng_png > 0, expected > 0)
        assert np.abs(rng_png.astype(np.int64) - expected).max() <= 1
        assert (rng_png > 0).sum() > 50
        rgb = cv2.imread(str(out / rgb_path))
        assert rgb.shape == (SIZE[1], SIZE[0], 3)
    meta = read_dataset_yaml(out)
    assert meta["stored_size"] == list(SIZE)
    assert meta["pose"]["composition"].startswith("T_world_cam(t_image) = T_world_body(t_image) @ T_body_lidar")
    bag_info = meta["splits"]["train"]["bags"][0]
    assert bag_info["lidar_topic"] == "/velodyne_points" and bag_info["image_topic"] == "/camera/image_raw"
    assert bag_info["T_body_lidar_source"] == "/tf_static" and bag_info["body_frame"] == "base_link"
    np.testing.assert_allclose(bag_info["T_body_lidar"], truth.T_base_lidar, atol=1e-12)
    assert meta["splits"]["train"]["frames"] == 8
    assert not any(p.name.startswith(".") for p in out.iterdir())

    assert build_dataset.main(["--summary", str(out)]) == 0
    table = capsys.readouterr().out
    assert "train" in table and " 8 " in table and "extent (m x m)" in table


@pytest.mark.parametrize(("fmt", "compressed"), [("ros2", True), ("mcap", False)])
def test_rosbag2_formats_match_ros1(drive, tmp_path, fmt, compressed):
    root, truth = drive
    bag = tmp_path / "drive2"
    write_drive_bag(bag, fmt, scans=8, sweep_s=0.0, compressed=compressed)
    assert _build(root / "drive.bag", tmp_path / "a", "train", root / "calib.yaml") == 0
    assert _build(bag, tmp_path / "b", "train", root / "calib.yaml", "--workers", "2") == 0
    ma, mb = read_manifest(tmp_path / "a", "train"), read_manifest(tmp_path / "b", "train")
    np.testing.assert_allclose(ma.T_world_cam, mb.T_world_cam, atol=1e-6)
    for p in ma.range_paths:
        np.testing.assert_array_equal(cv2.imread(str(tmp_path / "a" / p), cv2.IMREAD_UNCHANGED),
                                      cv2.imread(str(tmp_path / "b" / p), cv2.IMREAD_UNCHANGED))
    rgb_a = cv2.imread(str(tmp_path / "a" / ma.rgb_paths[3])).astype(int)
    rgb_b = cv2.imread(str(tmp_path / "b" / mb.rgb_paths[3])).astype(int)
    assert np.abs(rgb_a - rgb_b).mean() < (4 if compressed else 1e-9)


def test_sample_on_camera_and_densify(drive, tmp_path):
    root, truth = drive
    out = tmp_path / "ds"
    assert _build(root / "drive.bag", out, "train", root / "calib.yaml", "--sample-on", "camera", "--densify",
                  "--range-mode", "z") == 0
    manifest = read_manifest(out, "train")
    # every image within half a scan period of a scan
    near = np.abs(truth.image_stamps_ns[:, None] - truth.scan_stamps_ns[None, :]).min(axis=1) <= 50_000_000
    assert len(manifest) == int(near.sum())
    dense = cv2.imread(str(out / "train" / "range_dense" / "000004.png"), cv2.IMREAD_UNCHANGED)
    sparse = cv2.imread(str(out / "train" / "range" / "000004.png"), cv2.IMREAD_UNCHANGED)
    assert (dense > 0).sum() > (sparse > 0).sum()
    np.testing.assert_array_equal(dense[sparse > 0], sparse[sparse > 0])
    assert read_dataset_yaml(out)["range"]["mode"] == "z"


def test_deskew_moves_points_to_image_time(tmp_path):
    truth = write_drive_bag(tmp_path / "sweep.bag", "ros1", scans=6, sweep_s=0.1, image_offset_ns=40_000_000,
                            camera_hz=10.0, points=6000)
    write_calibration_yaml(tmp_path / "calib.yaml", truth)
    results = {}
    for flag in ([], ["--deskew"]):
        out = tmp_path / f"ds{len(flag)}"
        assert _build(tmp_path / "sweep.bag", out, "train", tmp_path / "calib.yaml", *flag) == 0
        stamps, _ = read_tum(out / "train" / "poses.tum")
        agree = []
        for k, stamp in enumerate(stamps):
            T_lidar_world = invert(truth.T_world_base(np.array([stamp]))[0] @ truth.T_base_lidar)
            at_image = (T_lidar_world[:3, :3] @ truth.points_world.T).T + T_lidar_world[:3, 3]
            want = brute_force_mm(at_image, truth.T_cam_lidar, truth.camera, SIZE)
            got = cv2.imread(str(out / "train" / "range" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED).astype(int)
            both = (want > 0) & (got > 0)
            agree.append(np.mean(np.abs(got[both] - want[both]) <= 2))
        results[bool(flag)] = float(np.mean(agree))
    assert results[True] > 0.97
    assert results[False] < 0.5


def test_tum_poses_partial_track_counts_skips(drive, tmp_path, capsys):
    root, truth = drive
    half = truth.scan_stamps_ns[len(truth.scan_stamps_ns) // 2]
    stamps = np.arange(T0_NS - 100_000_000, half, 10_000_000, dtype=np.int64)
    write_tum(tmp_path / "gt.tum", stamps, truth.T_world_base(stamps) @ truth.T_base_lidar)
    out = tmp_path / "ds"
    assert _build(root / "drive.bag", out, "train", root / "calib.yaml", "--poses", str(tmp_path / "gt.tum")) == 0
    printed = capsys.readouterr().out
    skipped = read_dataset_yaml(out)["splits"]["train"]["skipped"]
    assert skipped["no_pose_within_tolerance"] >= 3 and "no_pose_within_tolerance" in printed
    manifest = read_manifest(out, "train")
    assert len(manifest) + skipped["no_pose_within_tolerance"] == 8
    img_stamps, _ = read_tum(out / "train" / "poses.tum")
    for got, true in zip(manifest.T_world_cam, truth.T_world_cam(img_stamps), strict=True):
        deg, m = transform_error(got, true)
        assert m <= 1e-3 and deg <= 0.01


def test_safety_overwrite_add_split_and_compatibility(drive, tmp_path, capsys):
    root, truth = drive
    out = tmp_path / "ds"
    assert _build(root / "drive.bag", out, "train", root / "calib.yaml") == 0
    first = (out / "train" / "rgb" / "000000.png").stat().st_mtime_ns
    assert _build(root / "drive.bag", out, "train", root / "calib.yaml") == 1
    assert "--overwrite" in capsys.readouterr().err
    assert _build(root / "drive.bag", out, "test1", root / "calib.yaml") == 0
    assert set(read_dataset_yaml(out)["splits"]) == {"train", "test1"}
    assert (out / "train" / "rgb" / "000000.png").stat().st_mtime_ns == first
    # another calibration or stored size is refused
    other = yaml.safe_load((root / "calib.yaml").read_text())
    other["T_cam_lidar"][0][3] += 0.01
    other["translation_m"][0] += 0.01
    (tmp_path / "other.yaml").write_text(yaml.safe_dump(other))
    assert _build(root / "drive.bag", out, "test2", tmp_path / "other.yaml") == 1
    assert "calibration.T_cam_lidar" in capsys.readouterr().err
    assert build_dataset.main([str(root / "drive.bag"), "-o", str(out), "--split", "test2", "--calib",
                               str(root / "calib.yaml"), "--pose-topic", "/odom", "--size", "40x30",
                               "--no-progress"]) == 1
    assert "stored_size" in capsys.readouterr().err
    assert not (out / "test2").exists() and not (out / "dataset_test2.txt").exists()
    assert _build(root / "drive.bag", out, "train", root / "calib.yaml", "--overwrite") == 0
    assert len(read_manifest(out, "train")) == 8


def test_interrupted_build_leaves_no_split_and_resumes(drive, tmp_path, monkeypatch):
    root, truth = drive
    out = tmp_path / "ds"
    real = render_module.render_sample

    def flaky(job):
        if job.name == "000003.png":
            raise KeyboardInterrupt
        return real(job)

    monkeypatch.setattr(render_module, "render_sample", flaky)
    assert _build(root / "drive.bag", out, "train", root / "calib.yaml") == 130
    assert not (out / "train").exists() and not (out / "dataset_train.txt").exists()
    partial = out / ".train.partial"
    done = sorted(p.name for p in (partial / "rgb").glob("*.png"))
    # samples render in parallel threads: those before the interrupted one are written, it is not
    assert done[:3] == ["000000.png", "000001.png", "000002.png"] and "000003.png" not in done
    assert len(done) < 8
    stamp = (partial / "rgb" / "000001.png").stat().st_mtime_ns
    monkeypatch.setattr(render_module, "render_sample", real)
    assert _build(root / "drive.bag", out, "train", root / "calib.yaml", "--resume") == 0
    assert (out / "train" / "rgb" / "000001.png").stat().st_mtime_ns == stamp
    assert len(read_manifest(out, "train")) == 8 and not partial.exists()
    assert not (out / "train" / "build.yaml").exists()


def test_bag_is_not_modified(drive, tmp_path):
    root, _ = drive
    before = (root / "drive.bag").stat()
    os.chmod(root / "drive.bag", 0o444)
    try:
        assert _build(root / "drive.bag", tmp_path / "ds", "train", root / "calib.yaml") == 0
    finally:
        os.chmod(root / "drive.bag", 0o644)
    after = (root / "drive.bag").stat()
    assert (before.st_size, before.st_mtime_ns) == (after.st_size, after.st_mtime_ns)


def test_bad_inputs_one_line_errors(drive, tmp_path, capsys):
    root, truth = drive
    bag = root / "drive.bag"
    out = tmp_path / "ds"
    cases = [
        (["--lidar-topic", "/nope"], "lidar topic /nope not found; topics of type sensor_msgs/msg/PointCloud2: "
                                     "/velodyne_points (sensor_msgs/msg/PointCloud2)"),
        (["--image-topic", "/velodyne_points"], "expected one of sensor_msgs/msg/Image"),
        (["--pose-topic", "/tf_static", "--pose-parent", "world", "--pose-child", "base_link"], "no transform world->"),
    ]
    for extra, message in cases:
        assert _build(bag, out, "train", root / "calib.yaml", *extra) == 1
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    small = tmp_path / "small.yaml"
    small.write_text(yaml.safe_dump({"image_width": 64, "image_height": 48, "camera_matrix": {
        "rows": 3, "cols": 3, "data": [50.0, 0, 32, 0, 50, 24, 0, 0, 1]}, "distortion_model": "plumb_bob",
        "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.0] * 5}}))
    assert _build(bag, out, "train", root / "calib.yaml", "--camera-info", str(small)) == 1
    err = capsys.readouterr().err
    assert "/camera/image_raw images are 160x120" in err and "64x48" in err
    broken = yaml.safe_load((root / "calib.yaml").read_text())
    broken.pop("T_cam_lidar")
    (tmp_path / "broken.yaml").write_text(yaml.safe_dump(broken))
    assert _build(bag, out, "train", tmp_path / "broken.yaml") == 1
    assert "T_cam_lidar" in capsys.readouterr().err
    assert build_dataset.main([str(bag), "-o", str(out), "--split", "train", "--calib", str(root / "calib.yaml"),
                               "--pose-topic", "/odom", "--poses", str(tmp_path / "x.tum"), "--no-progress"]) == 1
    assert "give one pose source: --pose-topic TOPIC or --poses FILE.tum, not both" in capsys.readouterr().err
    assert build_dataset.main(["--summary", str(tmp_path / "nothing")]) == 1
    assert "dataset.yaml missing" in capsys.readouterr().err
    assert not out.exists() or not (out / "train").exists()


def test_empty_nan_and_unsupported_scans(tmp_path, capsys):
    camera = pinhole(32, 24, 25, 25, 15.5, 11.5)
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    rng = np.random.default_rng(9)
    with BagWriter(tmp_path / "b.bag", "ros1") as bag:
        bag.add_camera_info("/info", 0, "cam", camera)
        for k in range(6):
            s = 1_000_000_000 + k * 100_000_000
            bag.add_odometry("/odom", s - 1_000_000, "world", "velodyne", np.eye(4))
            pts = np.zeros(0 if k == 2 else 300, dtype)
            if k != 2:
                pts["x"], pts["y"], pts["z"] = rng.uniform(2, 9, 300), rng.uniform(-2, 2, 300), rng.uniform(-1, 1, 300)
                pts["x"][:10] = np.nan
            if k == 4:
                pts["x"] = np.inf
            bag.add_pointcloud2("/points", s, "velodyne", pts)
            bag.add_image("/img", s + 2_000_000, "cam", np.zeros((24, 32, 3), np.uint8))
        bag.add_odometry("/odom", 1_600_000_000, "world", "velodyne", np.eye(4))
    from fusionloc.calib.formats import Calibration, write_calibration

    T = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
    write_calibration(tmp_path / "c.yaml", Calibration(T, camera))
    out = tmp_path / "ds"
    assert build_dataset.main([str(tmp_path / "b.bag"), "-o", str(out), "--split", "s", "--calib",
                               str(tmp_path / "c.yaml"), "--pose-topic", "/odom", "--full-resolution",
                               "--no-progress"]) == 0
    assert "empty_scan 2" in capsys.readouterr().out
    assert len(read_manifest(out, "s")) == 4
    assert read_dataset_yaml(out)["stored_size"] == [32, 24]
    assert build_dataset.main([str(tmp_path / "b.bag"), "-o", str(out), "--split", "d", "--calib",
                               str(tmp_path / "c.yaml"), "--pose-topic", "/odom", "--full-resolution",
                               "--no-progress", "--deskew"]) == 1
    assert "--deskew needs a per-point time field" in capsys.readouterr().err


def test_image_of_another_size_mid_bag_is_a_one_line_error(tmp_path, capsys):
    camera = pinhole(32, 24, 25, 25, 15.5, 11.5)
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    with BagWriter(tmp_path / "b.bag", "ros1") as bag:
        bag.add_camera_info("/info", 0, "cam", camera)
        for k in range(5):
            s = 1_000_000_000 + k * 100_000_000
            bag.add_odometry("/odom", s - 1_000_000, "world", "velodyne", np.eye(4))
            pts = np.zeros(50, dtype)
            pts["x"] = 5.0
            bag.add_pointcloud2("/points", s, "velodyne", pts)
            bag.add_image("/img", s + 2_000_000, "cam", np.zeros((24, 40 if k == 3 else 32, 3), np.uint8))
        bag.add_odometry("/odom", 1_600_000_000, "world", "velodyne", np.eye(4))
    from fusionloc.calib.formats import Calibration, write_calibration

    T = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
    write_calibration(tmp_path / "c.yaml", Calibration(T, camera))
    assert build_dataset.main([str(tmp_path / "b.bag"), "-o", str(tmp_path / "ds"), "--split", "s", "--calib",
                               str(tmp_path / "c.yaml"), "--pose-topic", "/odom", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "b.bag: /img: image at 1302000000 ns is 40x24, intrinsics are 32x24" in err, err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "ds" / "s").exists()


def test_worker_processes_write_what_threads_write(drive, tmp_path):
    root, _ = drive
    assert _build(root / "drive.bag", tmp_path / "a", "train", root / "calib.yaml") == 0
    assert _build(root / "drive.bag", tmp_path / "b", "train", root / "calib.yaml", "--workers", "1") == 0
    assert (tmp_path / "a" / "dataset_train.txt").read_text() == (tmp_path / "b" / "dataset_train.txt").read_text()
    for sub in ("rgb", "range"):
        for path in sorted((tmp_path / "a" / "train" / sub).glob("*.png")):
            np.testing.assert_array_equal(cv2.imread(str(path), cv2.IMREAD_UNCHANGED),
                                          cv2.imread(str(tmp_path / "b" / "train" / sub / path.name),
                                                     cv2.IMREAD_UNCHANGED))


def test_several_bags_make_one_split(drive, tmp_path):
    root, truth = drive
    second = tmp_path / "second.bag"
    write_drive_bag(second, "ros1", scans=5, sweep_s=0.0, rng=3)
    out = tmp_path / "ds"
    assert build_dataset.main([str(root / "drive.bag"), str(second), "-o", str(out), "--split", "train", "--calib",
                               str(root / "calib.yaml"), "--pose-topic", "/odom", "--size", "80x60",
                               "--workers", "0", "--no-progress"]) == 0
    manifest = read_manifest(out, "train")
    assert len(manifest) == 13 and len(set(manifest.rgb_paths)) == 13
    bags = read_dataset_yaml(out)["splits"]["train"]["bags"]
    assert [b["frames"] for b in bags] == [8, 5] and bags[1]["path"].endswith("second.bag")


def test_plan_bag_gives_the_poses_a_build_stores(drive, tmp_path):
    from fusionloc.calib.formats import read_calibration
    from fusionloc.dataset.build import plan_bag
    from fusionloc.dataset.options import BuildOptions

    root, truth = drive
    assert _build(root / "drive.bag", tmp_path / "ds", "train", root / "calib.yaml") == 0
    calib = read_calibration(root / "calib.yaml")
    plan = plan_bag(root / "drive.bag", BuildOptions("train", pose_topic="/odom"), calib)
    stamps, _ = read_tum(tmp_path / "ds" / "train" / "poses.tum")
    np.testing.assert_array_equal(plan.image_stamps_ns[plan.image_index], stamps)
    np.testing.assert_allclose(plan.T_world_cam, read_manifest(tmp_path / "ds", "train").T_world_cam, atol=1e-5)
