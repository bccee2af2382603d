"""What a new user hit (issue 15): bad input gives one line naming the file, topic or field, exit 1,
nothing half-written, and the source untouched; a damaged bag still yields what is readable."""

from __future__ import annotations

import hashlib
import logging

import numpy as np
import pytest
import yaml

from fusionloc.calib.camera import pinhole
from fusionloc.calib.formats import Calibration, write_calibration
from fusionloc.dataset.bagwrite import BagWriter
from fusionloc.dataset.layout import read_dataset_yaml, read_manifest
from fusionloc.sim.synth_drive import write_calibration_yaml, write_drive_bag
from fusionloc.tools import build_dataset, export_poses, train_reloc

CAMERA = pinhole(32, 24, 25, 25, 15.5, 11.5)
T_CAM_LIDAR = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
XYZ = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")])


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    root = tmp_path_factory.mktemp("drive")
    truth = write_drive_bag(root / "drive.bag", "ros1", scans=6, sweep_s=0.0, points=800)
    write_calibration_yaml(root / "calib.yaml", truth)
    return root, truth


def _build(bag, out, calib, *extra):
    return build_dataset.main([str(bag), "-o", str(out), "--split", "train", "--calib", str(calib),
                               "--size", "32x24", "--no-progress", "--workers", "0", *extra])


def _one_line(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line]
    assert len(lines) == 1, err
    return lines[0]


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _tiny_bag(path, *, image=None, scan=None, extra=None, frames=6):
    """A small ROS1 bag: /points, /img, /info, /odom; ``image(bag, k, stamp)`` / ``scan(bag, k, stamp)``
    replace frame k's message when they return True; ``extra(bag)`` adds topics."""
    rng = np.random.default_rng(1)
    with BagWriter(path, "ros1") as bag:
        bag.add_camera_info("/info", 0, "cam", CAMERA)
        if extra:
            extra(bag)
        for k in range(frames):
            s = 1_000_000_000 + k * 100_000_000
            bag.add_odometry("/odom", s - 1_000_000, "world", "velodyne", np.eye(4))
            if not (scan and scan(bag, k, s)):
                pts = np.zeros(200, XYZ)
                pts["x"], pts["y"], pts["z"] = rng.uniform(2, 9, 200), rng.uniform(-2, 2, 200), rng.uniform(-1, 1, 200)
                bag.add_pointcloud2("/points", s, "velodyne", pts)
            if not (image and image(bag, k, s + 2_000_000)):
                bag.add_image("/img", s + 2_000_000, "cam", np.full((24, 32, 3), 40 * k, np.uint8))
        bag.add_odometry("/odom", 1_000_000_000 + frames * 100_000_000, "world", "velodyne", np.eye(4))
    write_calibration(path.with_suffix(".yaml"), Calibration(T_CAM_LIDAR, CAMERA))
    return path


def test_calibration_intrinsics_that_differ_from_camera_info_are_named_in_a_warning(drive, tmp_path, caplog):
    root, truth = drive
    other = tmp_path / "calib_720.yaml"
    write_calibration(other, Calibration(truth.T_cam_lidar, truth.camera.scaled(320, 240)))
    with caplog.at_level(logging.WARNING, logger="fusionloc.dataset.build"):
        assert _build(root / "drive.bag", tmp_path / "ds", other, "--pose-topic", "/odom") == 0
    warning = " ".join(r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    assert "/camera/camera_info topic (160x120" in warning and "differ from the calibration's (320x240" in warning
    assert "precedence: --camera-info FILE, then the CameraInfo topic, then the calibration" in warning
    meta = read_dataset_yaml(tmp_path / "ds")
    assert meta["camera"]["source"] == "/camera/camera_info topic" and meta["camera"]["intrinsics"]["width"] == 160
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="fusionloc.dataset.build"):  # the same camera: no warning
        assert _build(root / "drive.bag", tmp_path / "ds2", root / "calib.yaml", "--pose-topic", "/odom") == 0
    assert not [r for r in caplog.records if "differ from the calibration" in r.getMessage()]


def test_calibration_without_translation_is_the_error_the_docs_promise(drive, tmp_path, capsys):
    root, _ = drive
    data = yaml.safe_load((root / "calib.yaml").read_text())
    data.pop("translation_m")
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(data))
    assert _build(root / "drive.bag", tmp_path / "ds", tmp_path / "c.yaml", "--pose-topic", "/odom") == 1
    line = _one_line(capsys.readouterr().err)
    assert "c.yaml: missing field 'translation_m'" in line
    assert not (tmp_path / "ds").exists()


def test_export_poses_onto_a_folder_is_one_line_and_keeps_the_folder(drive, tmp_path, capsys):
    root, _ = drive
    folder = tmp_path / "poses.tum"
    folder.mkdir()
    (folder / "keep.txt").write_text("mine")
    assert export_poses.main([str(root / "drive.bag"), "--topic", "/odom", "-o", str(folder), "--overwrite"]) == 1
    line = _one_line(capsys.readouterr().err)
    assert "poses.tum: is a folder, expected a file path" in line
    assert (folder / "keep.txt").read_text() == "mine" and not list(tmp_path.glob(".*tmp"))


def _long_drive(path):
    """A ROS1 drive of several 1 MiB chunks."""
    truth = write_drive_bag(path, "ros1", scans=16, sweep_s=0.0, points=6000, size=(320, 240))
    write_calibration_yaml(path.with_suffix(".yaml"), truth)
    return path


def test_ros1_bag_cut_to_half_gives_the_frames_before_the_damage(tmp_path, capsys, caplog):
    full = _long_drive(tmp_path / "full.bag")
    cut = tmp_path / "cut.bag"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    before = _digest(cut)
    with caplog.at_level(logging.WARNING, logger="fusionloc.dataset.bagread"):
        assert _build(cut, tmp_path / "ds", full.with_suffix(".yaml"), "--size", "80x60") == 0
    warning = " ".join(r.getMessage() for r in caplog.records)
    assert "cut.bag: its index is unreadable (the file is cut short or damaged): read the" in warning
    assert "lost: " in warning and "rosbag reindex" in warning
    frames = len(read_manifest(tmp_path / "ds", "train"))
    assert 0 < frames < 16
    damage = read_dataset_yaml(tmp_path / "ds")["splits"]["train"]["bags"][0]["damage"]
    assert "lost: " in damage and "chunks" in damage
    assert _digest(cut) == before  # the source is only read
    # the first frames are the full bag's first frames
    assert _build(full, tmp_path / "all", full.with_suffix(".yaml"), "--size", "80x60") == 0
    np.testing.assert_allclose(read_manifest(tmp_path / "ds", "train").T_world_cam,
                               read_manifest(tmp_path / "all", "train").T_world_cam[:frames], atol=1e-9)
    # cut inside the first chunk: nothing is readable, and the error says how to go on
    capsys.readouterr()
    tiny = tmp_path / "tiny.bag"
    tiny.write_bytes(full.read_bytes()[:6000])
    assert _build(tiny, tmp_path / "none", full.with_suffix(".yaml")) == 1
    line = _one_line(capsys.readouterr().err)
    assert "tiny.bag: its index is unreadable" in line and "rosbag reindex" in line and "no message" in line


def test_random_bytes_named_bag(drive, tmp_path, capsys):
    root, _ = drive
    noise = tmp_path / "noise.bag"
    noise.write_bytes(np.random.default_rng(0).bytes(4096))
    assert _build(noise, tmp_path / "ds", root / "calib.yaml", "--pose-topic", "/odom") == 1
    line = _one_line(capsys.readouterr().err)
    assert "noise.bag: not a ROS1 bag, rosbag2 folder or mcap file" in line


def _wrong_step(bag, k, stamp):
    if k != 2:
        return False
    bag.add_message("/img", stamp, bag.types["sensor_msgs/msg/Image"](
        header=bag.header("/img", stamp, "cam"), height=24, width=32, encoding="rgb8", is_bigendian=0,
        step=95, data=np.zeros(95 * 24, np.uint8)))
    return True


def _bad_jpeg(bag, k, stamp):
    if k not in (2, 4):
        return False
    bag.add_message("/img", stamp, bag.types["sensor_msgs/msg/CompressedImage"](
        header=bag.header("/img", stamp, "cam"), format="jpeg", data=np.frombuffer(b"\xff\xd8 not a jpeg", np.uint8)))
    return True


def _jpeg_topic(bag, k, stamp):
    if _bad_jpeg(bag, k, stamp):
        return True
    bag.add_compressed_image("/img", stamp, "cam", np.full((24, 32, 3), 40 * k, np.uint8), "jpeg")
    return True


def _short_cloud(bag, k, stamp):
    if k != 3:
        return False
    pts = np.zeros(4, XYZ)
    msg_cls = bag.types["sensor_msgs/msg/PointCloud2"]
    field = bag.types["sensor_msgs/msg/PointField"]
    fields = [field(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
    bag.add_message("/points", stamp, msg_cls(header=bag.header("/points", stamp, "velodyne"), height=1, width=50,
                                              fields=fields, is_bigendian=False, point_step=12, row_step=600,
                                              data=pts.view(np.uint8), is_dense=True))
    return True


@pytest.mark.parametrize(("image", "scan", "skipped"), [(_wrong_step, None, {"bad_image": 1}),
                                                        (_jpeg_topic, None, {"bad_image": 2}),
                                                        (None, _short_cloud, {"bad_scan": 1})])
def test_skip_bad_messages_counts_them(tmp_path, capsys, image, scan, skipped):
    bag = _tiny_bag(tmp_path / "b.bag", image=image, scan=scan)
    calib = bag.with_suffix(".yaml")
    assert _build(bag, tmp_path / "ds", calib, "--pose-topic", "/odom") == 1
    line = _one_line(capsys.readouterr().err)
    assert "b.bag: /" in line and "(--skip-bad-messages skips malformed messages)" in line
    assert not (tmp_path / "ds" / "train").exists()
    assert _build(bag, tmp_path / "ds", calib, "--pose-topic", "/odom", "--skip-bad-messages") == 0
    printed = capsys.readouterr().out
    assert all(f"{k} {v}" in printed for k, v in skipped.items()), printed
    meta = read_dataset_yaml(tmp_path / "ds")["splits"]["train"]
    assert {k: meta["skipped"][k] for k in skipped} == skipped
    assert meta["frames"] == 6 - sum(skipped.values()) == len(read_manifest(tmp_path / "ds", "train"))
    assert meta["options"]["max_bad_messages"] == 10
    limit = sum(skipped.values()) - 1
    if limit:
        assert _build(bag, tmp_path / "ds2", calib, "--skip-bad-messages", "--max-bad-messages", str(limit)) == 1
        line = _one_line(capsys.readouterr().err)
        assert f"2 malformed messages (bad_image 2), more than --max-bad-messages {limit}" in line
        assert not (tmp_path / "ds2" / "train").exists()


def test_ambiguous_topic_names_only_the_candidates(tmp_path, capsys):
    def crowd(bag):
        for i in range(85):
            bag.add_odometry(f"/diag_{i:02d}", 0, "world", "base", np.eye(4))
        for name in ("/lidar_left", "/lidar_right"):
            bag.add_pointcloud2(name, 0, "velodyne", np.zeros(3, XYZ))

    bag = _tiny_bag(tmp_path / "b.bag", extra=crowd)
    assert _build(bag, tmp_path / "ds", bag.with_suffix(".yaml"), "--pose-topic", "/odom") == 1
    line = _one_line(capsys.readouterr().err)
    assert "several lidar topics of type sensor_msgs/msg/PointCloud2: /lidar_left" in line
    assert "/lidar_right" in line and "/points" in line and "/diag_" not in line and "/img" not in line


def test_pose_topic_is_found_by_type_when_it_is_the_only_one(drive, tmp_path, capsys):
    root, _ = drive
    assert _build(root / "drive.bag", tmp_path / "ds", root / "calib.yaml") == 0
    assert read_dataset_yaml(tmp_path / "ds")["splits"]["train"]["bags"][0]["pose_topic"] == "/odom"
    bag = _tiny_bag(tmp_path / "two.bag",
                    extra=lambda b: b.add_pose_stamped("/gps_pose", 0, "world", np.eye(4)))
    assert _build(bag, tmp_path / "ds2", bag.with_suffix(".yaml")) == 1
    line = _one_line(capsys.readouterr().err)
    assert "several pose topics" in line and "/gps_pose (geometry_msgs/msg/PoseStamped)" in line
    assert "/odom (nav_msgs/msg/Odometry)" in line and "give --pose-topic TOPIC or --poses FILE.tum" in line


@pytest.fixture(scope="module")
def dataset(drive, tmp_path_factory):
    root, _ = drive
    out = tmp_path_factory.mktemp("ds") / "ds"
    assert build_dataset.main([str(root / "drive.bag"), "-o", str(out), "--split", "train", "--calib",
                               str(root / "calib.yaml"), "--pose-topic", "/odom", "--size", "80x64", "--no-progress",
                               "--workers", "0"]) == 0
    return out


def _train(dataset, run, *extra):
    return train_reloc.main([str(dataset), "-o", str(run), "--epochs", "1", "--batch-size", "2", "--crop", "64",
                             "--resize", "80x64", "--workers", "0", "--threads", "1", "--no-progress", *extra])


def test_train_reloc_on_a_missing_folder(tmp_path, capsys):
    assert _train(tmp_path / "nowhere", tmp_path / "run") == 1
    line = _one_line(capsys.readouterr().err)
    assert "nowhere: no such dataset folder" in line and not (tmp_path / "run").exists()


def test_train_reloc_without_dataset_yaml(dataset, tmp_path, capsys):
    import shutil

    copy = tmp_path / "ds"
    shutil.copytree(dataset, copy)
    (copy / "dataset.yaml").unlink()
    assert _train(copy, tmp_path / "run") == 1
    line = _one_line(capsys.readouterr().err)
    assert "dataset.yaml: missing" in line and "reproducible" in line and not (tmp_path / "run").exists()
