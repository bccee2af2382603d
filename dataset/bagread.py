"""Read ROS bags (ROS1 ``.bag``, rosbag2 sqlite3 or mcap folders) through ``rosbags.highlevel.AnyReader``.

Messages stream lazily as ``(connection, t_ns, raw)``; only the topics asked for are read and only
what a caller deserialises is deserialised. Topics are found by message type when unambiguous;
every error is a one-line :class:`BagError` naming the bag and listing the topics present with their
types. Bags are opened read-only.
"""

from __future__ import annotations

import os
import queue
import struct
import threading
from collections.abc import Collection, Iterator
from pathlib import Path
from types import TracebackType
from typing import Any

from fusionloc.errors import BagError

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
POSE_TYPES = (ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED, TRANSFORM_STAMPED, TF_MESSAGE)
IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)


def bag_root(path: str | os.PathLike[str]) -> Path:
    """The path AnyReader opens: a ``.bag`` file, or the rosbag2 folder (also given one of its files)."""
    p = Path(path)
    if p.is_file() and p.suffix in (".db3", ".mcap") and (p.parent / "metadata.yaml").is_file():
        return p.parent
    if p.is_file() and p.name == "metadata.yaml":
        return p.parent
    return p


def header_stamp_ns(raw: bytes | memoryview, is_ros2: bool) -> int:
    """The header stamp of a serialised message whose first field is ``std_msgs/Header``.

    ROS1: ``seq`` (uint32) then ``stamp`` (uint32 sec, uint32 nsec), little-endian. CDR: a 4-byte
    encapsulation header (byte 1 is 1 for little-endian) then ``stamp`` (int32 sec, uint32 nanosec).
    Both put the stamp at bytes 4..12, which lets stamps be indexed without deserialising images.
    """
    if len(raw) < 12:
        raise BagError(f"message of {len(raw)} bytes is too short to hold a header")
    if is_ros2:
        sec, nsec = struct.unpack_from("<iI" if raw[1] == 1 else ">iI", raw, 4)
    else:
        sec, nsec = struct.unpack_from("<II", raw, 4)
    return int(sec) * 1_000_000_000 + int(nsec)


def _describe(topics: dict[str, str]) -> str:
    return ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"


class Bag:
    """One open bag: ``with Bag(path) as bag: for conn, t_ns, raw in bag.messages([...]): ...``."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = bag_root(path)
        self._reader: Any = None

    def __enter__(self) -> Bag:
        from rosbags.highlevel import AnyReader

        from fusionloc.dataset.bagwrite import ros_typestore

        if not self.path.exists():
            raise BagError(f"{self.path}: bag not found")
        is2 = self.path.suffix != ".bag"
        try:
            reader = AnyReader([self.path], default_typestore=ros_typestore("ros2" if is2 else "ros1"))
            reader.open()
        except Exception as err:  # rosbags raises several error types for unreadable bags
            raise BagError(f"{self.path}: cannot open bag ({_reason(err)})") from err
        self._reader = reader
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._reader.close()
        self._reader = None

    @property
    def is_ros2(self) -> bool:
        return bool(self._reader.is2)

    @property
    def topics(self) -> dict[str, str]:
        """Topic -> message type of every connection."""
        return {c.topic: c.msgtype for c in self._reader.connections}

    def message_count(self, topic: str) -> int:
        return sum(c.msgcount for c in self._reader.connections if c.topic == topic)

    def resolve_topic(self, topic: str | None, msgtypes: Collection[str], role: str) -> str:
        """``topic`` checked to exist with one of ``msgtypes``, or the only topic of those types."""
        present = self.topics
        if topic is not None:
            if topic not in present:
                raise BagError(f"{self.path}: {role} topic {topic} not found; topics: {_describe(present)}")
            if present[topic] not in msgtypes:
                raise BagError(f"{self.path}: {role} topic {topic} has type {present[topic]}, "
                               f"expected one of {', '.join(msgtypes)}")
            return topic
        matches = sorted(t for t, m in present.items() if m in msgtypes)
        if len(matches) == 1:
            return matches[0]
        what = "no" if not matches else "several"
        raise BagError(f"{self.path}: {what} {role} topics of type {' or '.join(msgtypes)} "
                       f"(name one with the {role} topic option); topics: {_describe(present)}")

    def messages(self, topics: Collection[str], prefetch: int = 0) -> Iterator[tuple[Any, int, bytes]]:
        """Lazy ``(connection, bag_time_ns, raw)`` of ``topics``, in bag time order.

        ``prefetch`` > 0 reads ahead in a thread (at most that many messages), so file reads
        overlap the caller's work.
        """
        conns = [c for c in self._reader.connections if c.topic in topics]
        if not conns:
            return
        stream = self._reader.messages(connections=conns)
        try:
            yield from (_read_ahead(stream, prefetch) if prefetch > 0 else stream)
        except Exception as err:  # truncated or corrupt chunks surface here
            raise BagError(f"{self.path}: cannot read messages of {', '.join(sorted(topics))} "
                           f"({_reason(err)})") from err

    def deserialize(self, raw: bytes, msgtype: str, topic: str = "") -> Any:
        try:
            return self._reader.deserialize(raw, msgtype)
        except Exception as err:
            raise BagError(f"{self.path}: cannot decode a {msgtype} message on {topic or 'a topic'} "
                           f"({_reason(err)})") from err

    def read(self, topics: Collection[str]) -> Iterator[tuple[str, int, Any]]:
        """Lazy deserialised ``(topic, bag_time_ns, msg)`` of ``topics``."""
        for conn, t_ns, raw in self.messages(topics):
            yield conn.topic, t_ns, self.deserialize(raw, conn.msgtype, conn.topic)

    def stamp_ns(self, raw: bytes, topic: str) -> int:
        """Header stamp of a raw Header-first message without deserialising it."""
        try:
            return header_stamp_ns(raw, self.is_ros2)
        except BagError as err:
            raise BagError(f"{self.path}: {topic}: {err}") from err


_END = object()


def _read_ahead(stream: Iterator[Any], size: int) -> Iterator[Any]:
    """Items of ``stream`` produced by a thread into a queue of ``size``; its errors re-raised here."""
    items: queue.Queue[Any] = queue.Queue(maxsize=size)
    stop = threading.Event()

    def produce() -> None:
        try:
            for item in stream:
                while not stop.is_set():
                    try:
                        items.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            items.put(_END)
        except BaseException as err:  # handed to the consumer
            items.put(err)

    thread = threading.Thread(target=produce, name="bag-read-ahead", daemon=True)
    thread.start()
    try:
        while True:
            item = items.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join()


def _reason(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) < 200 else text[:200] + "..."
