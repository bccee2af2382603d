"""Read ROS bags (ROS1 ``.bag``, rosbag2 sqlite3 or mcap folders) through ``rosbags.highlevel.AnyReader``.

Messages stream lazily as ``(connection, t_ns, raw)``; only the topics asked for are read and only
what a caller deserialises is deserialised. In a ROS1 bag whose chunks are stored uncompressed, the
messages of chosen topics can stay in the file: they stream as :class:`MessageRef` (position, size
and first bytes, enough for the header stamp), read in full only if a caller needs them. Topics are
found by message type when unambiguous; every error is a one-line :class:`BagError` naming the bag
and listing the topics present with their types. Bags are opened read-only.
"""

from __future__ import annotations

import heapq
import logging
import os
import queue
import struct
import threading
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

from fusionloc.dataset.rosmsg import ros_typestore
from fusionloc.errors import BagError

if TYPE_CHECKING:
    from fusionloc.dataset.bagsalvage import Salvage

log = logging.getLogger(__name__)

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


ROS1_MAGIC = b"#ROSBAG V2.0\n"
MCAP_MAGIC = b"\x89MCAP0\r\n"


def check_bag_kind(path: Path) -> None:
    """Refuse a path that is not a ROS1 bag, a rosbag2 folder or an mcap file, by its first bytes."""
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            raise BagError(f"{path}: not a ROS1 bag, rosbag2 folder or mcap file (a folder without metadata.yaml)")
        return
    with open(path, "rb") as f:
        head = f.read(len(ROS1_MAGIC))
    for magic, suffix in ((ROS1_MAGIC, ".bag"), (MCAP_MAGIC, ".mcap")):
        if head.startswith(magic):
            if path.suffix != suffix:
                raise BagError(f"{path}: holds a {suffix} recording; name it *{suffix}")
            return
    found = "an empty file" if not head else f"a file starting with {head[:8]!r}"
    raise BagError(f"{path}: not a ROS1 bag, rosbag2 folder or mcap file ({found})")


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


HEAD_BYTES = 16  # first bytes of a message kept in a MessageRef (the header stamp is at bytes 4..12)
_RECORD_PEEK = 128  # bytes read at a record: its header and the first bytes of its data
_OP_MSGDATA, _OP_CONNECTION = 2, 7  # ROS1 bag record types


@dataclass(frozen=True)
class MessageRef:
    """A serialised message left in place in an uncompressed ROS1 bag: ``size`` bytes at ``offset`` of
    ``path``, and its first bytes ``head``. Picklable: a worker process can read the message itself."""

    path: str
    offset: int
    size: int
    head: bytes

    def read(self) -> bytes:
        with open(self.path, "rb", buffering=0) as f:
            data = os.pread(f.fileno(), self.size, self.offset)
        if len(data) != self.size:
            raise BagError(f"{self.path}: message at byte {self.offset} is truncated "
                           f"({len(data)} of {self.size} bytes)")
        return data


def message_bytes(raw: bytes | MessageRef) -> bytes:
    """The serialised message of a ``(connection, t_ns, raw)`` item, read from the bag if left there."""
    return raw.read() if isinstance(raw, MessageRef) else raw


def deserialize_message(raw: bytes, msgtype: str, is_ros2: bool, source: str = "") -> Any:
    """A standard message deserialised away from its bag (e.g. in a worker process), with the
    default typestore of its serialisation (ROS1 or CDR)."""
    store = ros_typestore("ros2" if is_ros2 else "ros1")
    try:
        return store.deserialize_cdr(raw, msgtype) if is_ros2 else store.deserialize_ros1(raw, msgtype)
    except Exception as err:
        raise BagError(f"{source or 'bag'}: cannot decode a {msgtype} message ({_reason(err)})") from err


def _record_fields(header: bytes) -> dict[bytes, bytes]:
    """``name=value`` fields of a ROS1 record header (each prefixed by its uint32 length)."""
    fields, pos = {}, 0
    while pos + 4 <= len(header):
        (size,) = struct.unpack_from("<I", header, pos)
        name, _, value = header[pos + 4:pos + 4 + size].partition(b"=")
        fields[name] = value
        pos += 4 + size
    return fields


def _describe(topics: dict[str, str]) -> str:
    return ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"


class Bag:
    """One open bag: ``with Bag(path) as bag: for conn, t_ns, raw in bag.messages([...]): ...``."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = bag_root(path)
        self._reader: Any = None
        self._fd: int | None = None  # for reading uncompressed ROS1 messages in place
        self._plain: bool | None = None

    def __enter__(self) -> Bag:
        from rosbags.highlevel import AnyReader

        from fusionloc.dataset.bagsalvage import SalvagingReader

        if not self.path.exists():
            raise BagError(f"{self.path}: bag not found")
        check_bag_kind(self.path)
        is2 = self.path.suffix != ".bag"
        try:
            reader = AnyReader([self.path], default_typestore=ros_typestore("ros2" if is2 else "ros1"))
            if not is2:
                reader.readers = [SalvagingReader(self.path)]
            reader.open()
        except Exception as err:  # rosbags raises several error types for unreadable bags
            raise BagError(f"{self.path}: cannot open bag ({_reason(err)})") from err
        self._reader = reader
        salvage = self.salvage
        if salvage is not None:
            if not salvage.messages:
                reader.close()
                raise BagError(f"{self.path}: {salvage.describe()}; no message is readable")
            log.warning("%s: %s", self.path, salvage.describe())
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._reader.close()
        self._reader = None
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    @property
    def salvage(self) -> Salvage | None:
        """What was read of a ROS1 bag with a damaged or missing index (None for an intact bag)."""
        readers = getattr(self._reader, "readers", [])
        return getattr(readers[0], "salvage", None) if readers else None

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
        candidates = {t: m for t, m in present.items() if m in msgtypes}
        kinds = " or ".join(msgtypes)
        if topic is not None:
            if topic not in present:
                raise BagError(f"{self.path}: {role} topic {topic} not found; topics of type {kinds}: "
                               f"{_describe(candidates)}")
            if present[topic] not in msgtypes:
                raise BagError(f"{self.path}: {role} topic {topic} has type {present[topic]}, "
                               f"expected one of {', '.join(msgtypes)}; such topics: {_describe(candidates)}")
            return topic
        if len(candidates) == 1:
            return next(iter(candidates))
        if candidates:
            raise BagError(f"{self.path}: several {role} topics of type {kinds}: {_describe(candidates)} "
                           f"(name one with the {role} topic option)")
        raise BagError(f"{self.path}: no {role} topic of type {kinds} among its {len(present)} topics "
                       f"(types present: {', '.join(sorted(set(present.values()))) or 'none'})")

    def messages(self, topics: Collection[str], prefetch: int = 0,
                 refs: Collection[str] = ()) -> Iterator[tuple[Any, int, Any]]:
        """Lazy ``(connection, bag_time_ns, raw)`` of ``topics``, in bag time order.

        ``prefetch`` > 0 reads ahead in a thread (at most that many messages), so file reads
        overlap the caller's work. Messages of the topics in ``refs`` come as :class:`MessageRef`
        where the bag allows it (ROS1, uncompressed chunks), else as bytes: read them with
        :func:`message_bytes`, their header stamps with :meth:`stamp_ns`.
        """
        conns = [c for c in self._reader.connections if c.topic in topics]
        if not conns:
            return
        if self._in_place():
            stream: Iterator[tuple[Any, int, Any]] = self._ros1_in_place(conns, set(refs))
        else:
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

    def stamp_ns(self, raw: bytes | MessageRef, topic: str) -> int:
        """Header stamp of a raw Header-first message (or a :class:`MessageRef`) without deserialising it."""
        try:
            return header_stamp_ns(raw.head if isinstance(raw, MessageRef) else raw, self.is_ros2)
        except BagError as err:
            raise BagError(f"{self.path}: {topic}: {err}") from err


    # ROS1 messages read in place ---------------------------------------------------------------
    def _pread(self, size: int, offset: int) -> bytes:
        assert self._fd is not None
        data = os.pread(self._fd, size, offset)
        if not data:
            raise BagError(f"{self.path}: bag ends at byte {offset}, a record was expected there")
        return data

    def _record(self, pos: int) -> tuple[dict[bytes, bytes], int, int, bytes]:
        """Fields, data position, data length and first data bytes of the ROS1 record at ``pos``."""
        buf = self._pread(_RECORD_PEEK, pos)
        if len(buf) < 8:
            raise BagError(f"{self.path}: record at byte {pos} is truncated")
        (hlen,) = struct.unpack_from("<I", buf)
        if len(buf) < 8 + hlen + HEAD_BYTES:
            buf = self._pread(8 + hlen + HEAD_BYTES, pos)
        if len(buf) < 8 + hlen:
            raise BagError(f"{self.path}: record at byte {pos} is truncated")
        (dlen,) = struct.unpack_from("<I", buf, 4 + hlen)
        return _record_fields(buf[4:4 + hlen]), pos + 8 + hlen, dlen, buf[8 + hlen:8 + hlen + min(dlen, HEAD_BYTES)]

    def _in_place(self) -> bool:
        """Whether messages can be read in place: a ROS1 bag whose chunks are all uncompressed."""
        if self._plain is None:
            self._plain = False
            # the chunk and index tables of rosbags' ROS1 reader; any other reader streams through rosbags
            readers = getattr(self._reader, "readers", [])
            if (not self.is_ros2 and len(readers) == 1 and hasattr(readers[0], "indexes")
                    and hasattr(readers[0], "chunks")):
                self._fd = os.open(self.path, os.O_RDONLY)
                self._plain = all(self._record(pos)[0].get(b"compression") == b"none"
                                  for pos in readers[0].chunks)
        return self._plain

    def _ros1_in_place(self, conns: list[Any], refs: set[str]) -> Iterator[tuple[Any, int, Any]]:
        """rosbags' ROS1 index walk (the same order), each message record read from the file itself."""
        reader = self._reader.readers[0]
        indexes = [_tagged(reader.indexes[conn.id], conn) for conn in conns]
        for entry, conn in heapq.merge(*indexes, key=lambda item: item[0].time):
            pos = reader.chunks[entry.chunk_pos].datapos + entry.offset
            fields, start, size, head = self._record(pos)
            while fields.get(b"op") == bytes([_OP_CONNECTION]):  # connection records may precede it
                fields, start, size, head = self._record(start + size)
            if fields.get(b"op") != bytes([_OP_MSGDATA]):
                raise BagError(f"{self.path}: expected a message record at byte {pos}")
            if conn.topic in refs:
                yield conn, entry.time, MessageRef(str(self.path), start, size, head)
            else:
                data = self._pread(size, start) if size else b""
                if len(data) != size:
                    raise BagError(f"{self.path}: message at byte {start} is truncated")
                yield conn, entry.time, data


def _tagged(entries: list[Any], conn: Any) -> Iterator[tuple[Any, Any]]:
    return ((entry, conn) for entry in entries)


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
