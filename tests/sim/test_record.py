"""Rig simulator recordings: every bag format reads back with AnyReader, gt.tum agrees with /odom and
/tf_static, truth.yaml holds the true extrinsic, same seeds give byte-identical messages."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from scipy.spatial.transform import Rotation, Slerp

from fusionloc.calib.formats import read_calibration
from fusionloc.calib.transforms import from_quat_xyzw, invert, transform_error, transform_points
from fusionloc.dataset.rosmsg import ros_typestore
from fusionloc.dataset.tum import read_tum
from fusionloc.sim.record import (
    DriveConfig,
    SweepConfig,
    read_config,
    record_calib_sweep,
    record_drive,
    rig_from_seed,
)

RES = (64, 36)
FRAMES = 3
POINT_FIELDS = {"x": (0, 7), "y": (4, 7), "z": (8, 7), "intensity": (12, 7), "ring": (16, 4), "time": (18, 7)}


def _bag(out, fmt):
    return out / ("recording.bag" if fmt == "ros1" else "recording")


def read_messages(path, fmt, topics=None):
    """[(topic, msgtype, bag time, raw bytes, message)] in bag order."""
    with AnyReader([path], default_typestore=ros_typestore(fmt)) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        return [(c.topic, c.msgtype, t, bytes(raw), reader.deserialize(raw, c.msgtype))
                for c, t, raw in reader.messages(connections=conns)]


def stamp_ns(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def transform_of(translation, rotation):
    q = [rotation.x, rotation.y, rotation.z, rotation.w]
    return from_quat_xyzw(q, [translation.x, translation.y, translation.z])


@pytest.fixture(scope="module", params=["ros1", "ros2", "mcap"])
def drive(request, tmp_path_factory):
    fmt = request.param
    out = tmp_path_factory.mktemp(f"drive_{fmt}") / "out"
    config = DriveConfig(condition="test1", frames=FRAMES, seed=4, world_seed=2, format=fmt, resolution=RES,
                         pedestrians=3, extrinsic_seed=9)
    summary = record_drive(out, config)
    return out, fmt, config, summary, read_messages(_bag(out, fmt), fmt)


def test_bag_topics_types_counts(drive):
    out, fmt, config, summary, messages = drive
    types = {topic: msgtype for topic, msgtype, *_ in messages}
    assert types == {"/velodyne_points": "sensor_msgs/msg/PointCloud2", "/camera/image_raw": "sensor_msgs/msg/Image",
                     "/camera/camera_info": "sensor_msgs/msg/CameraInfo", "/odom": "nav_msgs/msg/Odometry",
                     "/tf_static": "tf2_msgs/msg/TFMessage"}
    counts = {t: sum(1 for m in messages if m[0] == t) for t in types}
    assert counts == summary.counts
    assert counts["/velodyne_points"] == FRAMES
    assert counts["/camera/image_raw"] == counts["/camera/camera_info"] == 9   # 30 Hz over 0.3 s
    assert counts["/odom"] == 31
    assert sorted(p.name for p in out.iterdir()) == sorted(["config.yaml", "gt.tum", "truth.yaml", _bag(out, fmt).name])


def test_stamps_monotonic_and_not_aligned(drive):
    _, _, _, _, messages = drive
    bag_times = [t for *_, t, _, _ in [(m[0], m[2], m[3], m[4]) for m in messages]]
    assert bag_times == sorted(bag_times)
    by_topic: dict[str, list[int]] = {}
    for topic, _, t, _, msg in messages:
        stamps = [tf.header.stamp for tf in msg.transforms] if topic == "/tf_static" else [msg.header.stamp]
        for s in stamps:
            by_topic.setdefault(topic, []).append(s.sec * 1_000_000_000 + s.nanosec)
        assert topic == "/tf_static" or stamp_ns(msg) == t      # header stamp = bag time
    for stamps in by_topic.values():
        assert np.all(np.diff(stamps) >= 0)
    scans = np.array(by_topic["/velodyne_points"])
    images = np.array(by_topic["/camera/image_raw"])
    np.testing.assert_array_equal(np.diff(scans), 100_000_000)
    assert np.abs(np.diff(images) - 1e9 / 30).max() <= 1
    assert not set(scans) & set(images)


def test_pointcloud2_fields_and_dtypes(drive):
    _, _, _, _, messages = drive
    clouds = [m[4] for m in messages if m[0] == "/velodyne_points"]
    for cloud in clouds:
        assert cloud.header.frame_id == "velodyne"
        fields = {f.name: (f.offset, f.datatype) for f in cloud.fields}
        assert fields == POINT_FIELDS
        assert cloud.point_step == 22 and cloud.height == 1 and cloud.width > 5000
        dtype = np.dtype({"names": list(POINT_FIELDS), "formats": ["<f4"] * 4 + ["<u2", "<f4"],
                          "offsets": [v[0] for v in POINT_FIELDS.values()], "itemsize": cloud.point_step})
        points = np.frombuffer(np.asarray(cloud.data, dtype=np.uint8).tobytes(), dtype=dtype)
        assert set(np.unique(points["ring"])) == set(range(16))
        assert 0 <= points["time"].min() and points["time"].max() < 0.1
        assert np.isfinite(points["x"]).all()


def test_images_and_camera_info(drive):
    _, _, config, _, messages = drive
    truth = read_calibration(_out(drive) / "truth.yaml")
    for topic, _, _, _, msg in messages:
        if topic == "/camera/image_raw":
            assert (msg.width, msg.height, msg.encoding, msg.step) == (*RES, "rgb8", RES[0] * 3)
            assert msg.header.frame_id == "camera_optical"
            assert len(msg.data) == RES[0] * RES[1] * 3 and np.asarray(msg.data).std() > 5
        if topic == "/camera/camera_info":
            K = np.asarray(getattr(msg, "K", getattr(msg, "k", None))).reshape(3, 3)
            D = np.asarray(getattr(msg, "D", getattr(msg, "d", None)))
            np.testing.assert_allclose(K, truth.camera.K)
            np.testing.assert_allclose(D, truth.camera.distortion)
            assert msg.distortion_model == "plumb_bob"


def _out(drive):
    return drive[0]


def test_truth_matches_tf_static(drive):
    out, _, config, _, messages = drive
    truth = read_calibration(out / "truth.yaml")
    tf = {(t.header.frame_id, t.child_frame_id): transform_of(t.transform.translation, t.transform.rotation)
          for m in messages if m[0] == "/tf_static" for t in m[4].transforms}
    T_base_lidar, T_base_cam = tf[("base_link", "velodyne")], tf[("base_link", "camera_optical")]
    rot_deg, trans_m = transform_error(invert(T_base_cam) @ T_base_lidar, truth.T_cam_lidar)
    assert rot_deg < 1e-5 and trans_m < 1e-7
    expected = rig_from_seed(config.extrinsic_seed, RES)
    np.testing.assert_allclose(truth.T_cam_lidar, expected.T_cam_lidar, atol=1e-12)
    np.testing.assert_allclose(truth.extra["T_base_cam"], T_base_cam, atol=1e-9)
    assert truth.extra["condition"] == "test1"
    assert truth.extra["seeds"] == {"seed": 4, "world_seed": 2, "extrinsic_seed": 9}
    assert truth.extra["target"]["hole_radius_m"] > 0
    assert DriveConfig.from_dict(truth.extra["simulation"]["config"]) == config
    assert read_config(out / "config.yaml") == config


def test_gt_tum_agrees_with_odom_and_tf_static(drive):
    out, _, _, _, messages = drive
    stamps, T_map_cam = read_tum(out / "gt.tum")
    images = [stamp_ns(m[4]) for m in messages if m[0] == "/camera/image_raw"]
    np.testing.assert_array_equal(stamps, images)
    odom = [m[4] for m in messages if m[0] == "/odom"]
    assert all(o.header.frame_id == "map" and o.child_frame_id == "base_link" for o in odom)
    t_odom = np.array([stamp_ns(o) for o in odom], dtype=np.int64)
    T_odom = np.array([transform_of(o.pose.pose.position, o.pose.pose.orientation) for o in odom])
    tf = {t.child_frame_id: transform_of(t.transform.translation, t.transform.rotation)
          for m in messages if m[0] == "/tf_static" for t in m[4].transforms}
    # interpolate /odom (100 Hz) to the camera stamps, then compose with base_link -> camera
    x = (stamps - t_odom[0]) * 1e-9
    xo = (t_odom - t_odom[0]) * 1e-9
    position = np.column_stack([np.interp(x, xo, T_odom[:, i, 3]) for i in range(3)])
    rotation = Slerp(xo, Rotation.from_matrix(T_odom[:, :3, :3]))(x).as_matrix()
    T_map_base = np.tile(np.eye(4), (len(x), 1, 1))
    T_map_base[:, :3, :3], T_map_base[:, :3, 3] = rotation, position
    for T_gt, T_b in zip(T_map_cam, T_map_base, strict=True):
        rot_deg, trans_m = transform_error(T_gt, T_b @ tf["camera_optical"])
        assert rot_deg < 0.01 and trans_m < 0.002


def test_same_seeds_give_identical_messages(tmp_path):
    config = DriveConfig(frames=2, seed=1, world_seed=1, format="ros2", resolution=RES, pedestrians=2)
    runs = {}
    for name, cfg in (("a", config), ("b", config), ("c", DriveConfig(**{**config.__dict__, "seed": 2}))):
        record_drive(tmp_path / name, cfg)
        runs[name] = [(m[0], m[2], m[3]) for m in read_messages(tmp_path / name / "recording", "ros2")]
    assert runs["a"] == runs["b"]
    other = {(topic, t): raw for topic, t, raw in runs["c"]}
    assert any(other[(topic, t)] != raw for topic, t, raw in runs["a"] if topic == "/velodyne_points")


def test_compressed_images(tmp_path):
    out = tmp_path / "c"
    record_drive(out, DriveConfig(frames=1, resolution=RES, compressed=True, format="ros2", pedestrians=0))
    messages = read_messages(out / "recording", "ros2", {"/camera/image_raw/compressed", "/camera/image_raw"})
    assert {m[0] for m in messages} == {"/camera/image_raw/compressed"}
    assert all(m[1] == "sensor_msgs/msg/CompressedImage" and "jpeg" in m[4].format for m in messages)
    assert bytes(messages[0][4].data[:2]) == b"\xff\xd8"


def test_calib_sweep_static_rig_and_board_truth(tmp_path):
    out = tmp_path / "sweep"
    config = SweepConfig(poses=3, hold_scans=1, resolution=RES, seed=3, format="ros1", extrinsic_seed=2)
    summary = record_calib_sweep(out, config)
    assert summary.counts["/velodyne_points"] == 3 and summary.counts["/camera/image_raw"] == 9
    assert read_config(out / "config.yaml") == config
    truth = read_calibration(out / "truth.yaml")
    poses = truth.extra["board_poses"]
    assert len(poses) == 3 and all(1.5 <= p["placement"]["distance_m"] <= 4.0 for p in poses)
    messages = read_messages(out / "recording.bag", "ros1", {"/velodyne_points", "/odom"})
    odom = np.array([[o.pose.pose.position.x, o.pose.pose.position.y] for t, *_, o in messages if t == "/odom"])
    assert np.ptp(odom, axis=0).max() == 0.0                      # the rig stands still
    board = SweepConfig().board
    for topic, _, t, _, cloud in messages:
        if topic != "/velodyne_points":
            continue
        pose = next(p for p in poses if p["start_ns"] <= t < p["end_ns"])
        data = np.asarray(cloud.data, dtype=np.uint8).reshape(-1, cloud.point_step)
        xyz = data[:, :12].copy().view("<f4").reshape(-1, 3).astype(np.float64)
        in_board = transform_points(invert(np.asarray(pose["T_lidar_board"])), xyz)
        near = (np.abs(in_board[:, 2]) < 0.08) & (np.abs(in_board[:, 0]) < board.width_m / 2) & (
            np.abs(in_board[:, 1]) < board.height_m / 2)
        assert near.sum() > 100
        # no return from inside a hole (a 2 cm margin for the range noise along grazing rays)
        shrunk = type(board)(**{**board.to_dict(), "hole_radius_m": board.hole_radius_m - 0.02})
        assert shrunk.contains_board_xy(in_board[near, :2]).mean() > 0.99
        rings = data[:, 16:18].copy().view("<u2").ravel()
        assert min(_rings_across_holes(in_board, rings, board)) >= 3


def _rings_across_holes(points_board, rings, board):
    """Per hole, the number of rings with board returns just left and just right of the hole."""
    on_board = np.abs(points_board[:, 2]) < 0.06
    counts = []
    for cx, cy, _ in board.hole_centers_board():
        n = 0
        for ring in np.unique(rings):
            row = on_board & (rings == ring) & (np.abs(points_board[:, 1] - cy) < board.hole_radius_m - 0.005)
            if not row.any():
                continue
            x = points_board[row, 0]
            half = np.sqrt(np.maximum(board.hole_radius_m**2 - (points_board[row, 1] - cy) ** 2, 0.0))
            left = (x < cx - half + 0.01) & (x > cx - half - 0.15)
            right = (x > cx + half - 0.01) & (x < cx + half + 0.15)
            n += bool(left.any() and right.any())
        counts.append(n)
    return counts


def test_loop_drive_covers_both_lanes_and_returns_to_its_start():
    from fusionloc.sim.trajectory import loop_drive

    drive = loop_drive(160.0, np.random.default_rng(3))
    seconds = drive.seconds_to_cover(drive.perimeter_m)
    assert np.isclose(drive.arclength([seconds])[0], drive.perimeter_m, atol=0.05)
    T = drive.poses(np.linspace(0.0, seconds, 400))
    assert np.linalg.norm(T[-1, :3, 3] - T[0, :3, 3]) < 0.1
    assert T[:, 1, 3].min() < -1.0 and T[:, 1, 3].max() > 1.0       # out on one lane, back on the other
    yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
    assert np.any(np.abs(yaw) < 0.1) and np.any(np.abs(np.abs(yaw) - np.pi) < 0.1)


def test_drive_of_loops_with_a_set_number_of_images(tmp_path):
    from fusionloc.sim.trajectory import loop_drive
    from fusionloc.sim.world import build_world

    config = DriveConfig(loops=0.03, images=4, seed=5, world_seed=1, format="ros2", resolution=RES, pedestrians=0)
    record_drive(tmp_path / "d", config)
    messages = read_messages(tmp_path / "d" / "recording", "ros2", {"/velodyne_points", "/camera/image_raw"})
    drive = loop_drive(build_world(1, "train", pedestrians=0).length_m, np.random.default_rng([5, 100]))
    scans = int(np.ceil(drive.seconds_to_cover(0.03 * drive.perimeter_m) * 10))
    assert sum(m[0] == "/velodyne_points" for m in messages) == scans
    assert sum(m[0] == "/camera/image_raw" for m in messages) == 4
    with pytest.raises(Exception, match="images"):
        DriveConfig(images=-1)
