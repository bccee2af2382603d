"""Read the intact part of a ROS1 bag whose index is damaged or missing (a recording cut short, a
file copied in part): the chunks are walked from the start of the file, as ``rosbag reindex`` does,
and every complete chunk before the damage is indexed in memory. The file is only read.

:class:`SalvagingReader` is rosbags' ROS1 reader with this fallback; :class:`Salvage` says what
was read and what was lost.
"""

from __future__ import annotations

import os
from collections import Counter, defaultdict
from dataclasses import dataclass
from io import BytesIO
from typing import Any, BinaryIO

from rosbags.rosbag1.reader import (
    Chunk,
    ChunkInfo,
    Header,
    IndexData,
    Reader,
    ReaderError,
    RecordType,
    decompressors,
    read_bytes,
    read_uint32,
)


@dataclass(frozen=True)
class Salvage:
    """What a walk over a damaged ROS1 bag found."""

    reason: str  # why the bag's own index could not be used
    chunks_read: int
    chunks_expected: int  # from the bag header
    messages: int
    readable_bytes: int  # the intact prefix of the file
    file_bytes: int

    def describe(self) -> str:
        lost = max(self.chunks_expected - self.chunks_read, 0)
        return (f"{self.reason}: read the {self.chunks_read} complete chunks "
                f"({self.messages} messages) in the first {self.readable_bytes} of {self.file_bytes} bytes; "
                f"lost: {lost} of {self.chunks_expected} chunks (`rosbag reindex` on a copy may recover more)")


class SalvagingReader(Reader):
    """rosbags' ROS1 reader; when the bag's index cannot be read, the intact chunks are indexed by a
    walk from the start of the file, and :attr:`salvage` describes the result."""

    def __init__(self, path: Any) -> None:
        super().__init__(path)
        self.salvage: Salvage | None = None

    def open(self) -> None:
        try:
            super().open()
        except ReaderError as err:
            text = " ".join(str(a) for a in err.args).lower()
            if "index" not in text:
                raise
            reason = ("the bag was never indexed (a recording that did not end cleanly)" if "not indexed" in text
                      else "its index is unreadable (the file is cut short or damaged)")
            self.bio = self.path.open("rb")
            try:
                self._walk(reason)
            except BaseException:
                self.bio.close()
                self.bio = None
                raise

    def _walk(self, reason: str) -> None:
        assert self.bio is not None
        bio = self.bio
        size = os.fstat(bio.fileno()).st_size
        bio.readline()  # the magic line, checked by Reader.open
        expected = Header.read(bio, RecordType.BAGHEADER).get_uint32("chunk_count")
        bio.seek(read_uint32(bio), os.SEEK_CUR)
        connections: dict[int, Any] = {}
        indexes: dict[int, list[IndexData]] = defaultdict(list)
        intact = bio.tell()
        while intact < size:
            try:
                header = Header.read(bio)
                datasize = read_uint32(bio)
                datapos = bio.tell()
                data = read_bytes(bio, datasize)
                if header.get_uint8("op") == RecordType.CHUNK:
                    decompress = decompressors[header.get_string("compression")]
                    counts, times = self._index_chunk(decompress(data), intact, connections, indexes)
                    self.chunks[intact] = Chunk(datasize, datapos, decompress)
                    self.chunk_infos.append(ChunkInfo(intact, min(times, default=0), max(times, default=0) + 1,
                                                      dict(counts)))
            except Exception:  # noqa: BLE001 (the first record that does not parse ends the intact part)
                break
            intact = bio.tell()
        self.connections = [conn._replace(msgcount=len(indexes[cid])) for cid, conn in connections.items()]
        self.indexes = {cid: sorted(indexes[cid]) for cid in connections}
        self.salvage = Salvage(reason, len(self.chunks), expected, sum(len(v) for v in self.indexes.values()),
                               intact, size)

    def _index_chunk(self, raw: bytes, chunk_pos: int, connections: dict[int, Any],
                     indexes: dict[int, list[IndexData]]) -> tuple[Counter[int], list[int]]:
        """Index the message records of one decompressed chunk; its connection records join ``connections``."""
        records = BytesIO(raw)
        counts: Counter[int] = Counter()
        times: list[int] = []
        entries: list[tuple[int, IndexData]] = []
        while records.tell() < len(raw):
            offset = records.tell()
            header = Header.read(records)
            op = header.get_uint8("op")
            if op == RecordType.CONNECTION:
                records.seek(offset)
                conn = self._connection_at(records)
                connections.setdefault(conn.id, conn)
            else:
                records.seek(read_uint32(records), os.SEEK_CUR)
                if op == RecordType.MSGDATA:
                    cid, time = header.get_uint32("conn"), header.get_time("time")
                    entries.append((cid, IndexData(time, chunk_pos, offset)))
                    counts[cid] += 1
                    times.append(time)
        if len(raw) != records.tell():
            raise ReaderError("chunk records overrun the chunk")
        for cid, entry in entries:  # only once the whole chunk parsed
            indexes[cid].append(entry)
        return counts, times

    def _connection_at(self, records: BinaryIO) -> Any:
        """A connection record parsed by rosbags' own reader, from ``records`` at its position."""
        bio, self.bio = self.bio, records
        try:
            return self.read_connection()
        finally:
            self.bio = bio
