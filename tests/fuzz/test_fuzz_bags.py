"""Fuzz the bag reader with damaged ROS1 bags and mcap files: cut short, bytes overwritten, bytes
inserted. Each gives its messages (never more than were written) or a one-line BagError."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from fuzzkit import FUZZ, failed, outcome
from hypothesis import given
from hypothesis import strategies as st

from fusionloc.dataset.bagread import Bag, message_bytes
from fusionloc.dataset.bagwrite import BagWriter

FOLDER = Path(tempfile.mkdtemp(prefix="fusionloc-fuzz-bags-"))
MESSAGES = 6


def _recording(fmt: str) -> bytes:
    path = FOLDER / ("source.bag" if fmt == "ros1" else "source")
    if not path.exists():
        with BagWriter(path, fmt) as bag:
            for k in range(MESSAGES // 2):
                bag.add_image("/img", k + 1, "cam", np.full((4, 4, 3), k, np.uint8))
                bag.add_odometry("/odom", k + 1, "world", "base", np.eye(4))
    return (path if fmt == "ros1" else next(path.glob("*.mcap"))).read_bytes()


@st.composite
def damaged(draw, fmt):
    data = bytearray(_recording(fmt))
    for _ in range(draw(st.integers(1, 3))):
        at = draw(st.integers(0, len(data)))
        kind = draw(st.sampled_from(["cut", "overwrite", "insert"]))
        patch = draw(st.binary(min_size=1, max_size=8))
        if kind == "cut":
            del data[at:]
        elif kind == "overwrite":
            data[at:at + len(patch)] = patch
        else:
            data[at:at] = patch
    return bytes(data)


def _read_all(path: Path) -> int:
    with Bag(path) as bag:
        topics = sorted(bag.topics)
        count = 0
        for conn, _, raw in bag.messages(topics, refs=topics):
            bag.deserialize(message_bytes(raw), conn.msgtype, conn.topic)
            count += 1
        return count


def _read_damaged(reader, name, content):
    """The number of messages read from damaged bag bytes written as ``name``, or the error."""
    path = FOLDER / name
    path.write_bytes(content)
    return outcome(reader, _read_all, path)


@FUZZ
@given(damaged("ros1"))
def test_ros1_bag(content):
    result = _read_damaged("ROS1 bag", "damaged.bag", content)
    if not failed(result):
        assert 0 < result <= MESSAGES   # salvage yields at least the first chunk, or refuses


@FUZZ
@given(damaged("mcap"))
def test_mcap_file(content):
    result = _read_damaged("mcap file", "damaged.mcap", content)
    if not failed(result):
        assert 0 <= result <= MESSAGES
