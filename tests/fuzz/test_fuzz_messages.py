"""Fuzz the decoders of bag messages: PointCloud2, Image, CompressedImage, CameraInfo, header stamps
and the raw pose parser. Each input gives its documented result or a one-line FusionlocError."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
from fuzzkit import FUZZ, outcome
from hypothesis import given
from hypothesis import strategies as st

from fusionloc.calib.camera import CameraModel
from fusionloc.dataset.bagread import header_stamp_ns
from fusionloc.dataset.images import RAW_ENCODINGS, camera_from_info, decode_compressed_bytes, decode_raw_image
from fusionloc.dataset.pointcloud import POINTFIELD_NUMPY, decode_pointcloud2
from fusionloc.dataset.poses import pose_from_raw

NAMES = st.sampled_from(["x", "y", "z", "intensity", "ring", "time", "t", ""])
FIELD = st.builds(SimpleNamespace, name=NAMES, offset=st.integers(-4, 40),
                  datatype=st.integers(0, 9), count=st.integers(-1, 3))


@st.composite
def clouds(draw):
    """A PointCloud2 of a valid layout (fields, padding, byte order, organized rows), its true points, and
    possibly a damage to one header value or the data."""
    names = ["x", "y", "z"] + draw(st.lists(st.sampled_from(["intensity", "ring", "time"]), unique=True))
    draw(st.randoms()).shuffle(names)
    any_code = st.sampled_from(list(POINTFIELD_NUMPY.values()))
    codes = {n: draw(st.sampled_from(["f4", "f8"]) if n in "xyz" else any_code) for n in names}
    order = draw(st.sampled_from("<>"))
    offsets, pos = {}, 0
    for n in names:
        pos += draw(st.integers(0, 3))
        offsets[n] = pos
        pos += np.dtype(codes[n]).itemsize
    step = pos + draw(st.integers(0, 5))
    height, width = draw(st.integers(0, 3)), draw(st.integers(0, 6))
    row_step = step * width + draw(st.integers(0, 7))
    dtype = np.dtype({"names": names, "formats": [order + codes[n] for n in names],
                      "offsets": [offsets[n] for n in names], "itemsize": step})
    values = draw(st.lists(st.floats(width=32) | st.sampled_from([np.nan, np.inf]), min_size=3 * height * width,
                           max_size=3 * height * width))
    points = np.zeros((height, width), dtype)
    for i, n in enumerate("xyz"):
        points[n] = np.asarray(values[i::3], np.float64).reshape(height, width)
    rows = np.zeros((height, row_step), np.uint8)
    if width:
        rows[:, :step * width] = points.view(np.uint8).reshape(height, step * width)
    data = rows.ravel()[: max(row_step * (height - 1) + step * width, 0)] if height else rows.ravel()
    fields = [SimpleNamespace(name=n, offset=offsets[n], datatype={v: k for k, v in POINTFIELD_NUMPY.items()}[codes[n]],
                              count=1) for n in names]
    msg = SimpleNamespace(height=height, width=width, fields=fields, is_bigendian=order == ">", point_step=step,
                          row_step=row_step, data=data)
    damage = draw(st.sampled_from(["none", "truncate", "point_step", "row_step", "width", "fields", "endianness"]))
    if damage == "truncate" and not len(data):
        damage = "none"
    if damage == "truncate":
        msg.data = data[: draw(st.integers(0, max(len(data) - 1, 0)))]
    elif damage in ("point_step", "row_step", "width"):
        setattr(msg, damage, draw(st.integers(-2, 200)))
    elif damage == "fields":
        msg.fields = draw(st.lists(FIELD, max_size=6))
    elif damage == "endianness":
        msg.is_bigendian = not msg.is_bigendian
    xyz = np.stack([points[n].ravel().astype(np.float64) for n in "xyz"], axis=1)
    return msg, damage, xyz


@FUZZ
@given(clouds())
def test_pointcloud2(case):
    msg, damage, xyz = case
    result = outcome("PointCloud2", decode_pointcloud2, msg, source="/points")
    if damage == "none":
        keep = np.isfinite(xyz.sum(axis=1))
        np.testing.assert_array_equal(result["xyz"], xyz[keep])
        np.testing.assert_array_equal(result["index"], np.flatnonzero(keep))
    elif not isinstance(result, Exception):
        assert result["xyz"].ndim == 2 and result["xyz"].shape[1] == 3 and np.isfinite(result["xyz"]).all()
        if damage == "truncate":
            raise AssertionError(f"{len(msg.data)} bytes accepted for {msg.height}x{msg.width} points")


@st.composite
def raw_images(draw):
    encoding = draw(st.sampled_from([*RAW_ENCODINGS, "RGB8", "bayer_rggb8", "16UC1", ""]))
    code, channels = RAW_ENCODINGS.get(encoding.lower(), ("u1", 3))
    h, w = draw(st.integers(-1, 5)), draw(st.integers(-1, 5))
    step = w * channels * np.dtype(code).itemsize + draw(st.integers(-3, 4))
    size = max(step, 0) * h + draw(st.integers(-4, 4))
    data = np.frombuffer(draw(st.binary(min_size=max(size, 0), max_size=max(size, 0))), np.uint8)
    return SimpleNamespace(encoding=encoding, height=h, width=w, step=step, is_bigendian=draw(st.integers(0, 1)),
                           data=data)


@FUZZ
@given(raw_images())
def test_image(msg):
    result = outcome("Image", decode_raw_image, msg, "/img")
    if not isinstance(result, Exception):
        assert result.dtype == np.uint8 and result.shape == (msg.height, msg.width, 3) and result.size


def _encoded(image_fmt):
    rgb, fmt = image_fmt
    ok, buf = cv2.imencode(".png" if fmt == "png" else ".jpg", rgb)
    assert ok
    return buf.tobytes()


JPEG_OR_PNG = st.tuples(st.integers(1, 6).flatmap(lambda n: st.binary(min_size=n * n * 3, max_size=n * n * 3).map(
    lambda b: np.frombuffer(b, np.uint8).reshape(int(round((len(b) / 3) ** 0.5)), -1, 3))),
    st.sampled_from(["png", "jpeg"])).map(_encoded)


@FUZZ
@given(st.one_of(st.binary(max_size=64), JPEG_OR_PNG,
                 st.tuples(JPEG_OR_PNG, st.integers(0, 200), st.binary(max_size=4)).map(
                     lambda t: t[0][:t[1]] + t[2] + t[0][t[1] + len(t[2]):])),
       st.sampled_from(["jpeg", "png", "bgr8; jpeg compressed bgr8", "tiff", ""]))
def test_compressed_image(data, fmt):
    result = outcome("CompressedImage", decode_compressed_bytes, np.frombuffer(data, np.uint8), fmt, "/img")
    if not isinstance(result, Exception):
        assert result.dtype == np.uint8 and result.ndim == 3 and result.shape[2] == 3


CAMERA_INFOS = st.builds(
    SimpleNamespace, width=st.integers(-2, 4000) | st.just(2**40), height=st.integers(-2, 3000),
    K=st.lists(st.floats() | st.integers(-10, 10_000), max_size=10)
    | st.tuples(st.floats(1, 5000), st.floats(1, 5000), st.floats(0, 4000), st.floats(0, 3000)).map(
        lambda f: [f[0], 0.0, f[2], 0.0, f[1], f[3], 0.0, 0.0, 1.0]),
    D=st.lists(st.floats(), max_size=9),
    distortion_model=st.sampled_from(["plumb_bob", "equidistant", "fisheye", "rational_polynomial", "", "PLUMB_BOB"]))


@FUZZ
@given(CAMERA_INFOS)
def test_camera_info(msg):
    result = outcome("CameraInfo", camera_from_info, msg, "/info")
    if not isinstance(result, Exception):
        assert isinstance(result, CameraModel) and result.width > 0 and result.height > 0
        assert np.isfinite(result.K).all() and np.isfinite(result.distortion).all()


@FUZZ
@given(st.binary(max_size=40), st.booleans())
def test_header_stamp(raw, is_ros2):
    result = outcome("header stamp", header_stamp_ns, raw, is_ros2)
    if not isinstance(result, Exception):
        assert len(raw) >= 12 and isinstance(result, int)


@FUZZ
@given(st.binary(max_size=160), st.sampled_from(["nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped",
                                                  "geometry_msgs/msg/TransformStamped",
                                                  "geometry_msgs/msg/PoseWithCovarianceStamped",
                                                  "sensor_msgs/msg/Image"]), st.booleans())
def test_pose_message(raw, msgtype, is_ros2):
    result = outcome("pose message", pose_from_raw, raw, msgtype, is_ros2)
    if not isinstance(result, Exception):
        _, _, _, tq = result
        assert np.isfinite(tq).all() and abs(np.linalg.norm(tq[3:]) - 1) < 1e-9


def test_negative_sizes_found_by_the_long_run_are_errors():
    fields = [SimpleNamespace(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
    cloud = SimpleNamespace(height=3, width=-1, fields=fields, is_bigendian=False, point_step=12, row_step=60,
                            data=np.zeros(200, np.uint8))
    assert "expected values >= 0" in str(outcome("PointCloud2", decode_pointcloud2, cloud, source="/points"))
    image = SimpleNamespace(encoding="rgb8", height=-2, width=2, step=6, is_bigendian=0, data=np.zeros(12, np.uint8))
    assert "image data holds 12 bytes" in str(outcome("Image", decode_raw_image, image, "/img"))
