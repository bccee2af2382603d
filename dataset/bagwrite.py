"""Write ROS bags (ROS1 ``.bag``, rosbag2 sqlite3 or mcap) with rosbags' own writers.

Used by the rig simulator to record drives and by tests to write tiny (and broken) bags.
Connections are created lazily per topic; header stamps are ``stamp_ns`` and the bag time of
each message equals its header stamp; messages are written in call order.

Typestores: :func:`fusionloc.dataset.rosmsg.ros_typestore`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.transforms import to_quat_xyzw, validate_transform
from fusionloc.dataset.rosmsg import BAG_FORMATS, BagFormat, ros_typestore
from fusionloc.errors import BagError, InputError

# sensor_msgs/PointField datatypes
POINTFIELD_TYPES: dict[str, int] = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}
IMAGE_ENCODINGS: dict[str, tuple[type[np.generic], int]] = {
    "rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "rgba8": (np.uint8, 4), "bgra8": (np.uint8, 4),
    "mono8": (np.uint8, 1), "mono16": (np.uint16, 1),
}
DISTORTION_MODEL_NAMES = {"pinhole": "plumb_bob", "fisheye": "equidistant"}
Frames = Sequence[tuple[str, str, ArrayLike]]


def pointcloud2_fields(dtype: np.dtype[Any]) -> list[tuple[str, int, int, int]]:
    """``(name, offset, datatype, count)`` of every field of a structured dtype, as PointField."""
    if dtype.names is None:
        raise InputError("points_structured: expected a numpy structured dtype with named fields")
    fields = []
    for name in dtype.names:
        base, offset = dtype.fields[name][:2]  # type: ignore[index]
        count = int(np.prod(base.shape)) if base.shape else 1
        code = f"{base.base.kind}{base.base.itemsize}"
        if code not in POINTFIELD_TYPES:
            raise InputError(f"points_structured field {name!r}: dtype {base} has no PointField datatype")
        fields.append((name, int(offset), POINTFIELD_TYPES[code], count))
    return fields


class BagWriter:
    """Context manager writing one bag: ``with BagWriter(path, "ros1") as bag: bag.add_...``.

    ``path`` is the ``.bag`` file for "ros1" and the bag folder for "ros2" (sqlite3) and "mcap".
    """

    def __init__(self, path: str | os.PathLike[str], fmt: BagFormat = "ros1") -> None:
        if fmt not in BAG_FORMATS:
            raise InputError(f"bag format: expected one of {', '.join(BAG_FORMATS)}, got {fmt!r}")
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"{self.path}: exists already, a bag is never overwritten")
        self.fmt = fmt
        self.typestore = ros_typestore(fmt)
        self._types = self.typestore.types
        self._connections: dict[str, tuple[Any, str]] = {}
        self._seq: dict[str, int] = {}
        self._writer: Any = None

    # --- context -------------------------------------------------------------------------
    def __enter__(self) -> BagWriter:
        if self.fmt == "ros1":
            from rosbags.rosbag1 import Writer as Writer1

            if self.path.suffix != ".bag":
                raise InputError(f"{self.path}: a ROS1 bag path must end in .bag")
            self._writer = Writer1(self.path)
        else:
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Writer2

            plugin = StoragePlugin.MCAP if self.fmt == "mcap" else StoragePlugin.SQLITE3
            self._writer = Writer2(self.path, version=9, storage_plugin=plugin)
        self._writer.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._writer.close()

    # --- plumbing ------------------------------------------------------------------------
    def _connection(self, topic: str, msgtype: str, latching: bool = False) -> Any:
        if topic in self._connections:
            conn, known = self._connections[topic]
            if known != msgtype:
                raise BagError(f"{self.path}: topic {topic} already has type {known}, not {msgtype}")
            return conn
        kwargs: dict[str, Any] = {"typestore": self.typestore}
        if self.fmt == "ros1" and latching:
            kwargs["latching"] = 1
        conn = self._writer.add_connection(topic, msgtype, **kwargs)
        self._connections[topic] = (conn, msgtype)
        return conn

    @property
    def types(self) -> dict[str, Any]:
        """The message classes of the bag's typestore, for :meth:`add_message`."""
        return dict(self._types)

    def add_message(self, topic: str, stamp_ns: int, msg: Any) -> None:
        """Any message built from :attr:`types`, as it is (a malformed one too, for tests)."""
        self._write(topic, stamp_ns, msg)

    def header(self, topic: str, stamp_ns: int, frame_id: str) -> Any:
        """A ``std_msgs/Header`` for a message of ``topic`` built for :meth:`add_message`."""
        return self._header(topic, stamp_ns, frame_id)

    def _write(self, topic: str, stamp_ns: int, msg: Any, latching: bool = False) -> None:
        msgtype = msg.__msgtype__
        conn = self._connection(topic, msgtype, latching)
        if self.fmt == "ros1":
            raw = self.typestore.serialize_ros1(msg, msgtype)
        else:
            raw = self.typestore.serialize_cdr(msg, msgtype)
        self._writer.write(conn, int(stamp_ns), raw)

    def _time(self, stamp_ns: int) -> Any:
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        return self._types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)

    def _header(self, topic: str, stamp_ns: int, frame_id: str) -> Any:
        header_cls = self._types["std_msgs/msg/Header"]
        if self.fmt == "ros1":
            seq = self._seq.get(topic, 0)
            self._seq[topic] = seq + 1
            return header_cls(seq=seq, stamp=self._time(stamp_ns), frame_id=frame_id)
        return header_cls(stamp=self._time(stamp_ns), frame_id=frame_id)

    def _pose(self, T_in: ArrayLike, name: str) -> Any:
        T = validate_transform(T_in, name)
        q = to_quat_xyzw(T)
        t = self._types
        return t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=t["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                        w=float(q[3])))

    def _transform(self, T_in: ArrayLike, name: str) -> Any:
        T = validate_transform(T_in, name)
        q = to_quat_xyzw(T)
        t = self._types
        return t["geometry_msgs/msg/Transform"](
            translation=t["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            rotation=t["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                     w=float(q[3])))

    def _pose_with_covariance(self, T: ArrayLike, covariance: ArrayLike | None) -> Any:
        cov = np.zeros(36) if covariance is None else np.asarray(covariance, dtype=np.float64).ravel()
        if cov.size != 36:
            raise InputError(f"covariance: expected 36 values (6x6), got {cov.size}")
        return self._types["geometry_msgs/msg/PoseWithCovariance"](pose=self._pose(T, "T_parent_child"),
                                                                   covariance=cov)

    def _transform_stamped(self, topic: str, stamp_ns: int, parent: str, child: str, T: ArrayLike) -> Any:
        return self._types["geometry_msgs/msg/TransformStamped"](
            header=self._header(topic, stamp_ns, parent), child_frame_id=child,
            transform=self._transform(T, f"T_{parent}_{child}"))

    # --- sensors -------------------------------------------------------------------------
    def add_pointcloud2(self, topic: str, stamp_ns: int, frame_id: str, points_structured: NDArray[Any], *,
                        bigendian: bool = False, point_step: int | None = None,
                        organized_shape: tuple[int, int] | None = None) -> None:
        """A ``sensor_msgs/PointCloud2`` from a structured array (N,) (fields = its dtype fields).

        ``point_step`` larger than the dtype's itemsize pads each point; ``organized_shape`` (H,W)
        writes an organized cloud (H*W must equal N).
        """
        pts = np.asarray(points_structured).ravel()
        src = pts.dtype
        step = src.itemsize if point_step is None else int(point_step)
        if step < src.itemsize:
            raise InputError(f"point_step: {step} is smaller than the point size {src.itemsize}")
        order: Literal["<", ">"] = ">" if bigendian else "<"
        names = list(src.names or ())
        layout = np.dtype({"names": names,  # type: ignore[call-overload]
                           "formats": [src.fields[n][0].newbyteorder(order) for n in names],  # type: ignore[index]
                           "offsets": [src.fields[n][1] for n in names],  # type: ignore[index]
                           "itemsize": step})
        packed = np.zeros(len(pts), dtype=layout)
        for n in names:
            packed[n] = pts[n]
        height, width = (1, len(pts)) if organized_shape is None else organized_shape
        if height * width != len(pts):
            raise InputError(f"organized_shape: {height}x{width} does not hold {len(pts)} points")
        point_field = self._types["sensor_msgs/msg/PointField"]
        fields = [point_field(name=n, offset=o, datatype=d, count=c)
                  for n, o, d, c in pointcloud2_fields(src)]
        dense = all(np.isfinite(pts[n]).all() for n in ("x", "y", "z") if n in names)
        msg = self._types["sensor_msgs/msg/PointCloud2"](
            header=self._header(topic, stamp_ns, frame_id), height=height, width=width, fields=fields,
            is_bigendian=bigendian, point_step=step, row_step=step * width,
            data=packed.view(np.uint8).ravel(), is_dense=bool(dense))
        self._write(topic, stamp_ns, msg)

    def add_image(self, topic: str, stamp_ns: int, frame_id: str, image: NDArray[Any], encoding: str = "rgb8",
                  row_padding: int = 0) -> None:
        """A ``sensor_msgs/Image``; ``image`` (H,W[,C]) holds the channels in ``encoding``'s order."""
        if encoding not in IMAGE_ENCODINGS:
            raise InputError(f"encoding: expected one of {sorted(IMAGE_ENCODINGS)}, got {encoding!r}")
        dtype, channels = IMAGE_ENCODINGS[encoding]
        img = np.asarray(image)
        shape_ok = img.shape[2:] in ((), (1,), (channels,)) and (img.ndim == 2) == (channels == 1)
        if img.dtype != dtype or not shape_ok:
            raise InputError(f"image: {encoding} expects {np.dtype(dtype)} with {channels} channel(s), "
                             f"got {img.dtype} {img.shape}")
        h, w = img.shape[:2]
        row = img.reshape(h, -1).astype(np.dtype(dtype).newbyteorder("<")).view(np.uint8)
        if row_padding:
            row = np.concatenate([row, np.zeros((h, int(row_padding)), np.uint8)], axis=1)
        msg = self._types["sensor_msgs/msg/Image"](
            header=self._header(topic, stamp_ns, frame_id), height=h, width=w, encoding=encoding,
            is_bigendian=0, step=row.shape[1], data=np.ascontiguousarray(row).ravel())
        self._write(topic, stamp_ns, msg)

    def add_compressed_image(self, topic: str, stamp_ns: int, frame_id: str, rgb_uint8: NDArray[np.uint8],
                             fmt: str = "jpeg") -> None:
        """A ``sensor_msgs/CompressedImage`` (jpeg or png) of an RGB image (H,W,3) uint8."""
        if fmt not in ("jpeg", "png"):
            raise InputError(f"compressed format: expected 'jpeg' or 'png', got {fmt!r}")
        bgr = cv2.cvtColor(rgb_uint8, cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", bgr)
        if not ok:
            raise InputError(f"image: OpenCV could not encode it as {fmt}")
        msg = self._types["sensor_msgs/msg/CompressedImage"](
            header=self._header(topic, stamp_ns, frame_id), format=f"bgr8; {fmt} compressed bgr8",
            data=buf.ravel())
        self._write(topic, stamp_ns, msg)

    def add_camera_info(self, topic: str, stamp_ns: int, frame_id: str, camera: CameraModel) -> None:
        """A ``sensor_msgs/CameraInfo`` of ``camera`` (plumb_bob or equidistant; R = I; P = [K|0])."""
        K = camera.K
        P = np.concatenate([K, np.zeros((3, 1))], axis=1).ravel()
        roi = self._types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                             do_rectify=False)
        matrices = {"D": camera.distortion.copy(), "K": K.ravel().copy(), "R": np.eye(3).ravel(), "P": P}
        if self.fmt != "ros1":
            matrices = {k.lower(): v for k, v in matrices.items()}
        msg = self._types["sensor_msgs/msg/CameraInfo"](
            header=self._header(topic, stamp_ns, frame_id), height=camera.height, width=camera.width,
            distortion_model=DISTORTION_MODEL_NAMES[camera.model], binning_x=0, binning_y=0, roi=roi,
            **matrices)
        self._write(topic, stamp_ns, msg)

    # --- poses ---------------------------------------------------------------------------
    def add_odometry(self, topic: str, stamp_ns: int, frame_id: str, child_frame_id: str,
                     T_parent_child: ArrayLike) -> None:
        """A ``nav_msgs/Odometry`` whose pose is ``T_parent_child`` (zero twist and covariances)."""
        t = self._types
        twist = t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                               angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
            covariance=np.zeros(36))
        msg = t["nav_msgs/msg/Odometry"](header=self._header(topic, stamp_ns, frame_id),
                                         child_frame_id=child_frame_id,
                                         pose=self._pose_with_covariance(T_parent_child, None), twist=twist)
        self._write(topic, stamp_ns, msg)

    def add_pose_stamped(self, topic: str, stamp_ns: int, frame_id: str, T_parent_child: ArrayLike) -> None:
        """A ``geometry_msgs/PoseStamped``."""
        msg = self._types["geometry_msgs/msg/PoseStamped"](header=self._header(topic, stamp_ns, frame_id),
                                                           pose=self._pose(T_parent_child, "T_parent_child"))
        self._write(topic, stamp_ns, msg)

    def add_pose_with_covariance_stamped(self, topic: str, stamp_ns: int, frame_id: str,
                                         T_parent_child: ArrayLike,
                                         covariance: ArrayLike | None = None) -> None:
        """A ``geometry_msgs/PoseWithCovarianceStamped`` (covariance 6x6, zeros by default)."""
        msg = self._types["geometry_msgs/msg/PoseWithCovarianceStamped"](
            header=self._header(topic, stamp_ns, frame_id),
            pose=self._pose_with_covariance(T_parent_child, covariance))
        self._write(topic, stamp_ns, msg)

    def add_transform_stamped(self, topic: str, stamp_ns: int, frame_id: str, child_frame_id: str,
                              T_parent_child: ArrayLike) -> None:
        """A ``geometry_msgs/TransformStamped`` on its own topic."""
        self._write(topic, stamp_ns, self._transform_stamped(topic, stamp_ns, frame_id, child_frame_id,
                                                             T_parent_child))

    def add_tf(self, topic: str, stamp_ns: int, frames: Frames, *, latching: bool = False) -> None:
        """A ``tf2_msgs/TFMessage`` of ``[(parent, child, T_parent_child), ...]`` stamped ``stamp_ns``."""
        transforms = [self._transform_stamped(topic, stamp_ns, p, c, T) for p, c, T in frames]
        self._write(topic, stamp_ns, self._types["tf2_msgs/msg/TFMessage"](transforms=transforms), latching)

    def add_tf_static(self, stamp_ns: int, frames: Frames) -> None:
        """``/tf_static`` (latched in ROS1) with ``[(parent, child, T_parent_child), ...]``."""
        self.add_tf("/tf_static", stamp_ns, frames, latching=True)
