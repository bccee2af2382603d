"""BagWriter -> Bag round trips in all three formats, message decoding, and broken bags."""

from __future__ import annotations

import numpy as np
import pytest

from fusionloc.calib.camera import CameraModel, pinhole
from fusionloc.calib.transforms import from_rotvec
from fusionloc.dataset.bagread import POINTCLOUD2, Bag, header_stamp_ns
from fusionloc.dataset.bagwrite import BagWriter
from fusionloc.dataset.images import camera_from_info, decode_image, resize_rgb
from fusionloc.dataset.pointcloud import decode_pointcloud2, pointcloud2_view
from fusionloc.dataset.poses import read_pose_track, read_static_transforms
from fusionloc.errors import BagError

FORMATS = [("ros1", "x.bag"), ("ros2", "x_ros2"), ("mcap", "x_mcap")]
CLOUD_DTYPE = np.dtype([("intensity", "<f4"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("ring", "<u2"),
                        ("time", "<f8")])


def _cloud(n: int, rng: np.random.Generator) -> np.ndarray:
    pts = np.zeros(n, CLOUD_DTYPE)
    for name in ("x", "y", "z"):
        pts[name] = rng.normal(size=n) * 5
    pts["intensity"] = rng.uniform(0, 100, n)
    pts["ring"] = rng.integers(0, 16, n)
    pts["time"] = np.linspace(0, 0.1, n)
    pts["x"][3] = np.nan
    pts["z"][7] = np.inf
    return pts


def _read_all(path):
    with Bag(path) as bag:
        return bag.topics, list(bag.read(list(bag.topics)))


@pytest.fixture(params=FORMATS, ids=[f for f, _ in FORMATS])
def bag_path(request, tmp_path):
    fmt, name = request.param
    return fmt, tmp_path / name


def test_pointcloud_layouts_round_trip(bag_path):
    fmt, path = bag_path
    rng = np.random.default_rng(1)
    clouds = [_cloud(12, rng) for _ in range(3)]
    with BagWriter(path, fmt) as bag:
        bag.add_pointcloud2("/plain", 10, "lidar", clouds[0])
        bag.add_pointcloud2("/padded_be", 20, "lidar", clouds[1], bigendian=True, point_step=48)
        bag.add_pointcloud2("/organized", 30, "lidar", clouds[2], organized_shape=(3, 4), point_step=40)
    topics, msgs = _read_all(path)
    assert set(topics.values()) == {POINTCLOUD2}
    finite = [np.isfinite(np.stack([c["x"], c["y"], c["z"]], 1)).all(1) for c in clouds]
    for (topic, _, msg), cloud, keep in zip(sorted(msgs, key=lambda m: m[1]), clouds, finite, strict=True):
        out = decode_pointcloud2(msg, ["ring", "time", "intensity"], source=topic)
        np.testing.assert_array_equal(out["index"], np.flatnonzero(keep))
        want = np.stack([cloud["x"], cloud["y"], cloud["z"]], 1)[keep].astype(np.float64)
        np.testing.assert_array_equal(out["xyz"], want)
        np.testing.assert_array_equal(out["ring"], cloud["ring"][keep])
        np.testing.assert_array_equal(out["time"], cloud["time"][keep])
        assert out["time"].dtype == np.float64 and out["time"].dtype.isnative
        view = pointcloud2_view(msg)
        assert len(view) == 12
    organized = next(m for t, _, m in msgs if t == "/organized")
    assert (organized.height, organized.width, organized.point_step) == (3, 4, 40)


def test_pointcloud_missing_xyz_and_empty(tmp_path):
    path = tmp_path / "b.bag"
    with BagWriter(path, "ros1") as bag:
        bag.add_pointcloud2("/noz", 1, "lidar", np.zeros(4, [("x", "<f4"), ("y", "<f4"), ("intensity", "<f4")]))
        bag.add_pointcloud2("/empty", 2, "lidar", np.zeros(0, CLOUD_DTYPE))
        nan_cloud = np.zeros(5, CLOUD_DTYPE)
        nan_cloud["x"] = np.nan
        bag.add_pointcloud2("/nan", 3, "lidar", nan_cloud)
    _, msgs = _read_all(path)
    by_topic = {t: m for t, _, m in msgs}
    with pytest.raises(BagError, match=r"/noz: PointCloud2 has no z field \(fields: x, y, intensity\)"):
        decode_pointcloud2(by_topic["/noz"], source="/noz")
    with pytest.raises(BagError, match=r"no nope field \(fields: intensity, x, y, z, ring, time\)"):
        decode_pointcloud2(by_topic["/empty"], ["ring", "nope"])
    empty = decode_pointcloud2(by_topic["/empty"], ["ring"])
    assert empty["xyz"].shape == (0, 3) and empty["ring"].shape == (0,)
    assert decode_pointcloud2(by_topic["/nan"])["xyz"].shape == (0, 3)


def test_pointcloud_short_data_is_an_error(tmp_path):
    path = tmp_path / "b.bag"
    with BagWriter(path, "ros1") as bag:
        bag.add_pointcloud2("/p", 1, "lidar", np.zeros(4, CLOUD_DTYPE))
    _, [(_, _, msg)] = _read_all(path)
    msg.width = 8  # header claims more points than the data holds
    with pytest.raises(BagError, match="/p: PointCloud2 data holds"):
        decode_pointcloud2(msg, source="/p")


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16"])
def test_image_encodings_with_step_padding(tmp_path, encoding):
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    alpha = np.full((5, 7, 1), 200, np.uint8)
    gray = rng.integers(0, 256, (5, 7), dtype=np.uint8)
    arrays = {"rgb8": rgb, "bgr8": rgb[..., ::-1], "rgba8": np.concatenate([rgb, alpha], 2),
              "bgra8": np.concatenate([rgb[..., ::-1], alpha], 2), "mono8": gray,
              "mono16": gray.astype(np.uint16) * 256 + 77}
    expected = np.repeat(gray[..., None], 3, 2) if encoding.startswith("mono") else rgb
    path = tmp_path / "i.bag"
    with BagWriter(path, "ros1") as bag:
        bag.add_image("/img", 5, "cam", np.ascontiguousarray(arrays[encoding]), encoding, row_padding=5)
    _, [(_, _, msg)] = _read_all(path)
    assert msg.step > msg.width * (2 if encoding == "mono16" else 1)
    np.testing.assert_array_equal(decode_image(msg, "/img"), expected)


def test_compressed_images_and_camera_info(bag_path):
    fmt, path = bag_path
    rgb = np.zeros((24, 32, 3), np.uint8)
    rgb[:, :16] = (200, 30, 10)
    rgb[:, 16:] = (10, 60, 220)
    cam = CameraModel("fisheye", 32, 24, np.array([[20.0, 0, 16], [0, 21.0, 12], [0, 0, 1]]),
                      np.array([0.01, -0.02, 0.003, 0.0]))
    with BagWriter(path, fmt) as bag:
        bag.add_compressed_image("/png", 1, "cam", rgb, "png")
        bag.add_compressed_image("/jpg", 2, "cam", rgb, "jpeg")
        bag.add_camera_info("/info", 3, "cam", cam)
        bag.add_camera_info("/info_pinhole", 3, "cam", pinhole(32, 24, 20, 20, 15.5, 11.5, (0.1, 0, 0, 0, 0)))
    _, msgs = _read_all(path)
    by_topic = {t: m for t, _, m in msgs}
    np.testing.assert_array_equal(decode_image(by_topic["/png"]), rgb)
    jpeg_error = np.abs(decode_image(by_topic["/jpg"]).astype(int) - rgb)
    assert jpeg_error[:, :12].max() < 10 and jpeg_error[:, 20:].max() < 10  # away from the colour edge
    back = camera_from_info(by_topic["/info"])
    assert back.model == "fisheye" and back.size == (32, 24)
    np.testing.assert_allclose(back.K, cam.K)
    np.testing.assert_allclose(back.distortion, cam.distortion)
    assert camera_from_info(by_topic["/info_pinhole"]).distortion[0] == 0.1


def test_unsupported_and_broken_images(tmp_path):
    path = tmp_path / "i.bag"
    with BagWriter(path, "ros1") as bag:
        bag.add_image("/img", 1, "cam", np.zeros((4, 4, 3), np.uint8), "rgb8")
        bag.add_compressed_image("/c", 1, "cam", np.zeros((4, 4, 3), np.uint8), "png")
    _, msgs = _read_all(path)
    raw = next(m for t, _, m in msgs if t == "/img")
    raw.encoding = "bayer_rggb8"
    with pytest.raises(BagError, match=r"/img: image encoding 'bayer_rggb8' is not supported \(supported: rgb8"):
        decode_image(raw, "/img")
    comp = next(m for t, _, m in msgs if t == "/c")
    comp.data = np.zeros(10, np.uint8)
    with pytest.raises(BagError, match="cannot be decoded"):
        decode_image(comp, "/c")
    comp.format = "tiff"
    with pytest.raises(BagError, match="format 'tiff' is not supported"):
        decode_image(comp, "/c")


def test_resize_rgb_sizes_and_quality():
    import cv2

    img = np.zeros((720, 1280, 3), np.uint8)
    assert resize_rgb(img, (455, 256)).shape == (256, 455, 3)
    assert resize_rgb(img, (1280, 720)) is img
    assert resize_rgb(img[:100, :100], (160, 120)).shape == (120, 160, 3)
    yy, xx = np.mgrid[0:720, 0:1280]
    smooth = np.stack([xx * 255 // 1279, yy * 255 // 719, (xx + yy) * 255 // 1998], 2).astype(np.uint8)
    area = cv2.resize(smooth, (455, 256), interpolation=cv2.INTER_AREA).astype(int)
    assert np.abs(resize_rgb(smooth, (455, 256)).astype(int) - area).max() <= 2


def test_pose_messages_and_tf_round_trip(bag_path):
    fmt, path = bag_path
    rng = np.random.default_rng(3)
    poses = [from_rotvec(rng.normal(size=3) * 0.5, rng.normal(size=3)) for _ in range(4)]
    stamps = [1_000_000_000 + k * 50_000_000 for k in range(4)]
    with BagWriter(path, fmt) as bag:
        bag.add_tf_static(0, [("base_link", "velodyne", poses[0]), ("velodyne", "camera", poses[1])])
        for s, T in zip(stamps, poses, strict=True):
            bag.add_odometry("/odom", s, "map", "base_link", T)
            bag.add_pose_stamped("/pose", s, "map", T)
            bag.add_pose_with_covariance_stamped("/pose_cov", s, "map", T, np.eye(6).ravel())
            bag.add_transform_stamped("/transform", s, "map", "base_link", T)
            bag.add_tf("/tf", s, [("map", "odom", np.eye(4)), ("odom", "base_link", T)])
    with Bag(path) as bag:
        for topic in ("/odom", "/pose", "/pose_cov", "/transform"):
            track = read_pose_track(bag, topic)
            np.testing.assert_array_equal(track.stamps_ns, stamps)
            np.testing.assert_allclose(track.T_parent_child, np.stack(poses), atol=1e-12)
            assert track.parent == "map"
        tf = read_pose_track(bag, "/tf", "odom", "base_link")
        np.testing.assert_allclose(tf.T_parent_child, np.stack(poses), atol=1e-12)
        inverse = read_pose_track(bag, "/tf", "base_link", "odom")
        np.testing.assert_allclose(inverse.T_parent_child @ tf.T_parent_child, np.tile(np.eye(4), (4, 1, 1)),
                                   atol=1e-12)
        static = read_static_transforms(bag)
        np.testing.assert_allclose(static.lookup("base_link", "camera"), poses[0] @ poses[1], atol=1e-12)
        np.testing.assert_allclose(static.lookup("camera", "base_link"), np.linalg.inv(poses[0] @ poses[1]),
                                   atol=1e-12)
        assert static.lookup("base_link", "nowhere") is None
        with pytest.raises(BagError, match=r"no transform map->velodyne \(transforms present: map->odom, "
                                           r"odom->base_link\)"):
            read_pose_track(bag, "/tf", "map", "velodyne")
        with pytest.raises(BagError, match="give the parent and child frames"):
            read_pose_track(bag, "/tf")


def test_header_stamp_peek_matches_deserialised(bag_path):
    fmt, path = bag_path
    with BagWriter(path, fmt) as bag:
        bag.add_image("/img", 1_234_567_890_123, "cam", np.zeros((2, 2, 3), np.uint8))
        bag.add_odometry("/odom", 2**33 + 17, "map", "base", np.eye(4))
    with Bag(path) as bag:
        for conn, _, raw in bag.messages(["/img", "/odom"]):
            msg = bag.deserialize(raw, conn.msgtype)
            want = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            assert header_stamp_ns(raw, bag.is_ros2) == want


def test_topic_resolution_lists_topics(tmp_path):
    path = tmp_path / "t.bag"
    with BagWriter(path, "ros1") as bag:
        bag.add_image("/a", 1, "cam", np.zeros((2, 2, 3), np.uint8))
        bag.add_image("/b", 1, "cam", np.zeros((2, 2, 3), np.uint8))
    with Bag(path) as bag:
        assert bag.resolve_topic("/a", ["sensor_msgs/msg/Image"], "image") == "/a"
        with pytest.raises(BagError, match=r"several image topics of type sensor_msgs/msg/Image: "
                                           r"/a \(sensor_msgs/msg/Image\), /b"):
            bag.resolve_topic(None, ["sensor_msgs/msg/Image"], "image")
        with pytest.raises(BagError, match=r"t.bag: no lidar topic of type sensor_msgs/msg/PointCloud2 among its 2 "
                                           r"topics \(types present: sensor_msgs/msg/Image\)"):
            bag.resolve_topic(None, [POINTCLOUD2], "lidar")
        with pytest.raises(BagError, match=r"lidar topic /points not found; topics of type "
                                           r"sensor_msgs/msg/PointCloud2: none"):
            bag.resolve_topic("/points", [POINTCLOUD2], "lidar")
        with pytest.raises(BagError, match="has type sensor_msgs/msg/Image, expected one of"):
            bag.resolve_topic("/a", [POINTCLOUD2], "lidar")


def _write_small(path, fmt):
    with BagWriter(path, fmt) as bag:
        for k in range(20):
            bag.add_image("/img", k, "cam", np.full((8, 8, 3), k, np.uint8))


@pytest.mark.parametrize(("fmt", "name", "suffix"), [("ros1", "x.bag", None), ("ros2", "x2", ".db3"),
                                                     ("mcap", "x3", ".mcap")])
def test_truncated_bags_raise_bag_error(tmp_path, fmt, name, suffix):
    path = tmp_path / name
    _write_small(path, fmt)
    target = path if suffix is None else next(path.glob(f"*{suffix}"))
    data = target.read_bytes()
    target.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match=str(path.name)):
        with Bag(path) as bag:
            for _ in bag.messages(list(bag.topics)):
                pass


def test_unindexed_and_missing_bags(tmp_path):
    path = tmp_path / "u.bag"
    _write_small(path, "ros1")
    data = bytearray(path.read_bytes())
    at = data.index(b"index_pos=") + len(b"index_pos=")
    data[at:at + 8] = bytes(8)  # a bag whose recording was never indexed
    path.write_bytes(bytes(data))
    with Bag(path) as bag:  # every chunk is intact: all of it is read, and the salvage says so
        assert len(list(bag.messages(["/img"]))) == 20
        assert bag.salvage is not None and bag.salvage.chunks_read == bag.salvage.chunks_expected == 1
        assert bag.salvage.describe().startswith("the bag was never indexed")
    with pytest.raises(BagError, match="nope.bag: bag not found"):
        Bag(tmp_path / "nope.bag").__enter__()
    garbage = tmp_path / "g.bag"
    garbage.write_bytes(b"not a bag at all")
    with pytest.raises(BagError, match="g.bag: not a ROS1 bag, rosbag2 folder or mcap file"):
        Bag(garbage).__enter__()


def test_writer_refuses_existing_and_type_change(tmp_path):
    path = tmp_path / "w.bag"
    _write_small(path, "ros1")
    with pytest.raises(BagError, match="exists already"):
        BagWriter(path, "ros1")
    with pytest.raises(BagError, match="already has type"):
        with BagWriter(tmp_path / "v.bag", "ros1") as bag:
            bag.add_image("/x", 1, "cam", np.zeros((2, 2, 3), np.uint8))
            bag.add_odometry("/x", 2, "map", "base", np.eye(4))


def test_read_ahead_yields_the_same_stream_and_its_errors(tmp_path):
    from fusionloc.dataset.bagread import _read_ahead

    path = tmp_path / "r.bag"
    _write_small(path, "ros1")
    with Bag(path) as bag:
        plain = [(c.topic, t, bytes(r)) for c, t, r in bag.messages(["/img"])]
        ahead = [(c.topic, t, bytes(r)) for c, t, r in bag.messages(["/img"], prefetch=3)]
    assert plain == ahead and len(plain) == 20

    def failing():
        yield 1
        raise ValueError("chunk 2 is corrupt")

    with pytest.raises(ValueError, match="chunk 2 is corrupt"):
        list(_read_ahead(failing(), 2))
    early = _read_ahead(iter(range(100)), 2)
    assert next(early) == 0
    early.close()  # the reading thread stops when the consumer does


def _mixed_ros1(path, compression=None):
    """Images, clouds and odometry in small chunks, the cloud connection first written mid-bag."""
    from rosbags.rosbag1 import Writer

    from fusionloc.dataset.rosmsg import ros_typestore

    store, rng = ros_typestore("ros1"), np.random.default_rng(3)
    with BagWriter(path.with_name("plain_" + path.name), "ros1") as plain:  # messages serialised by BagWriter
        for k in range(12):
            plain.add_image("/img", 1000 + 10 * k, "cam", rng.integers(0, 255, (6, 9, 3), dtype=np.uint8))
            if k >= 4:
                plain.add_pointcloud2("/cloud", 1001 + 10 * k, "lidar", _cloud(50, rng))
            if k % 3 == 0:
                plain.add_odometry("/odom", 1002 + 10 * k, "map", "base", np.eye(4))
    writer = Writer(path)
    if compression is not None:
        writer.set_compression(compression)
    writer.chunk_threshold = 3000  # several chunks
    with Bag(path.with_name("plain_" + path.name)) as src, writer:
        conns = {}
        for conn, t_ns, raw in src.messages(list(src.topics)):
            if conn.topic not in conns:
                conns[conn.topic] = writer.add_connection(conn.topic, conn.msgtype, typestore=store)
            writer.write(conns[conn.topic], t_ns, raw)


def test_ros1_messages_read_in_place_match_rosbags(tmp_path):
    import pickle

    from fusionloc.dataset.bagread import MessageRef, message_bytes

    path = tmp_path / "mixed.bag"
    _mixed_ros1(path)
    with Bag(path) as bag:
        topics = sorted(bag.topics)
        want = [(c.topic, t, bytes(r)) for c, t, r in bag._reader.messages(connections=bag._reader.connections)]
        items = list(bag.messages(topics, refs=["/img", "/cloud"]))
        assert [(c.topic, t, message_bytes(r)) for c, t, r in items] == want
        refs = [(c, r) for c, _, r in items if c.topic in ("/img", "/cloud")]
        assert refs and all(isinstance(r, MessageRef) for _, r in refs)
        assert all(isinstance(r, bytes) for c, _, r in items if c.topic == "/odom")
        for conn, ref in refs:
            msg = bag.deserialize(ref.read(), conn.msgtype)
            assert bag.stamp_ns(ref, conn.topic) == msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        copy = pickle.loads(pickle.dumps(refs[0][1]))  # a worker process reads it itself
        assert copy.read() == refs[0][1].read()
        assert [message_bytes(r) for _, _, r in bag.messages(["/cloud"], prefetch=2, refs=["/cloud"])] == \
               [r for t, _, r in want if t == "/cloud"]


def test_compressed_ros1_chunks_come_as_bytes(tmp_path):
    from rosbags.rosbag1 import Writer

    path = tmp_path / "lz4.bag"
    _mixed_ros1(path, Writer.CompressionFormat.LZ4)
    with Bag(path) as bag:
        items = list(bag.messages(["/img", "/cloud"], refs=["/img", "/cloud"]))
        assert len(items) == 20 and all(isinstance(r, bytes) for _, _, r in items)


def test_in_place_read_of_a_truncated_message(tmp_path):
    from fusionloc.dataset.bagread import MessageRef

    path = tmp_path / "mixed.bag"
    _mixed_ros1(path)
    with Bag(path) as bag:
        ref = next(r for _, _, r in bag.messages(["/img"], refs=["/img"]))
    moved = MessageRef(ref.path, path.stat().st_size - 10, ref.size, ref.head)
    with pytest.raises(BagError, match=r"mixed.bag: message at byte \d+ is truncated"):
        moved.read()
