"""Pose tracks: read from bag pose topics or ``/tf``, interpolate (linear + SLERP), static transforms.

A :class:`PoseTrack` holds ``T_parent_child`` at strictly increasing header stamps. Interpolation
is linear in translation and SLERP in rotation (scipy ``Rotation``, per bracketing pair); within
``tolerance_ns`` outside the track the end segment continues at constant velocity; a query farther
out, or inside a gap longer than ``max_gap_ns``, is invalid (never extrapolated beyond that).
"""

from __future__ import annotations

import logging
import math
import struct
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from fusionloc.calib.transforms import invert, poses_from_tq
from fusionloc.dataset.bagread import (
    ODOMETRY,
    POSE_COV_STAMPED,
    POSE_STAMPED,
    POSE_TYPES,
    TF_MESSAGE,
    TRANSFORM_STAMPED,
    Bag,
)
from fusionloc.errors import BagError, InputError

log = logging.getLogger(__name__)
Array = NDArray[np.float64]


NEAR_PI_RAD = 3.0  # relative rotations above this go through scipy (the closed-form log is ill-conditioned)


def slerp_matrices(R_a: Array, R_b: Array, frac: NDArray[np.float64]) -> Array:
    """SLERP of rotation matrices (M,3,3): ``R_a exp(frac log(R_a^T R_b))``, ``frac`` (M,).

    Closed-form log (axis-angle from the skew part and the trace) and exp (Rodrigues) in numpy;
    rotations farther apart than ``NEAR_PI_RAD`` use ``scipy.spatial.transform.Rotation``. For
    the few poses per sample of a build this is many times faster than scipy's per-call overhead.
    """
    D = np.einsum("mji,mjk->mik", R_a, R_b)  # R_a^T R_b
    skew = np.stack([D[:, 2, 1] - D[:, 1, 2], D[:, 0, 2] - D[:, 2, 0], D[:, 1, 0] - D[:, 0, 1]], axis=1)
    sin_theta = 0.5 * np.linalg.norm(skew, axis=1)
    theta = np.arctan2(sin_theta, 0.5 * (np.trace(D, axis1=1, axis2=2) - 1.0))
    small = sin_theta < 1e-6
    scale = np.where(small, 1.0 + theta * theta / 6.0, theta / np.where(small, 1.0, sin_theta))
    rotvec = 0.5 * skew * scale[:, None] * frac[:, None]
    far = theta > NEAR_PI_RAD
    if far.any():
        rotvec[far] = Rotation.from_matrix(D[far]).as_rotvec() * frac[far, None]
    # Rodrigues: exp([r]x) = I + sin(a)/a [r]x + (1 - cos(a))/a^2 [r]x^2
    a = np.linalg.norm(rotvec, axis=1)
    tiny = a < 1e-8
    safe = np.where(tiny, 1.0, a)
    c1 = np.where(tiny, 1.0 - a * a / 6.0, np.sin(a) / safe)
    c2 = np.where(tiny, 0.5 - a * a / 24.0, (1.0 - np.cos(a)) / (safe * safe))
    K = np.zeros((len(a), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -rotvec[:, 2], rotvec[:, 1], -rotvec[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = rotvec[:, 2], -rotvec[:, 1], rotvec[:, 0]
    E = np.eye(3) + c1[:, None, None] * K + c2[:, None, None] * (K @ K)
    return R_a @ E


@dataclass(frozen=True)
class PoseTrack:
    """``T_parent_child`` (N,4,4) at ``stamps_ns`` (N,), strictly increasing."""

    stamps_ns: NDArray[np.int64]
    T_parent_child: Array
    parent: str = ""
    child: str = ""

    def __post_init__(self) -> None:
        stamps = np.asarray(self.stamps_ns, dtype=np.int64)
        T = np.asarray(self.T_parent_child, dtype=np.float64)
        if stamps.ndim != 1 or T.shape != (len(stamps), 4, 4):
            raise InputError(f"pose track: expected stamps (N,) and poses (N,4,4), got {stamps.shape} and {T.shape}")
        if len(stamps) == 0:
            raise InputError("pose track: no poses")
        if np.any(np.diff(stamps) <= 0):
            raise InputError("pose track: stamps must be strictly increasing")
        object.__setattr__(self, "stamps_ns", stamps)
        object.__setattr__(self, "T_parent_child", T)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @classmethod
    def from_unsorted(cls, stamps_ns: ArrayLike, T_parent_child: ArrayLike, parent: str = "", child: str = "",
                      source: str = "pose track") -> PoseTrack:
        """Sort by stamp; repeated stamps keep their first pose (logged)."""
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        if len(stamps) == 0:
            raise BagError(f"{source}: no poses")
        order = np.argsort(stamps, kind="stable")
        stamps = stamps[order]
        first = np.ones(len(stamps), dtype=bool)
        first[1:] = stamps[1:] != stamps[:-1]
        if not first.all():
            log.warning("%s: %d poses repeat an earlier stamp; the first of each is kept", source,
                        int((~first).sum()))
        if np.any(order[1:] < order[:-1]):
            log.info("%s: poses were not in stamp order; sorted by header stamp", source)
        return cls(stamps[first], np.asarray(T_parent_child, dtype=np.float64)[order][first], parent, child)

    def interpolate(self, stamps_ns: ArrayLike, tolerance_ns: int,
                    max_gap_ns: int | None = None) -> tuple[Array, NDArray[np.bool_]]:
        """Poses (M,4,4) at ``stamps_ns`` (M,) and ``valid`` (M,); invalid rows are NaN.

        Inside the track: linear translation and SLERP between the bracketing poses. Up to
        ``tolerance_ns`` outside it: the first or last segment continued at constant velocity (a
        single pose is held). Farther out, or inside a gap longer than ``max_gap_ns``: invalid.
        """
        query = np.atleast_1d(np.asarray(stamps_ns, dtype=np.int64))
        t = self.stamps_ns
        out = np.full((len(query), 4, 4), np.nan)
        valid = (query >= t[0] - tolerance_ns) & (query <= t[-1] + tolerance_ns)
        if len(t) == 1:
            out[valid] = self.T_parent_child[0]
            return out, valid
        # bracketing segment [right - 1, right]; the end segments also serve just outside the track
        right = np.clip(np.searchsorted(t, query, side="left"), 1, len(t) - 1)
        if max_gap_ns is not None:
            inside = (query > t[0]) & (query < t[-1]) & (t[right] != query)
            valid &= ~inside | (t[right] - t[right - 1] <= max_gap_ns)
        if not valid.any():
            return out, valid
        left, right = right[valid] - 1, right[valid]
        frac = (query[valid] - t[left]) / (t[right] - t[left]).astype(np.float64)  # < 0 or > 1 outside
        T_left, T_right = self.T_parent_child[left], self.T_parent_child[right]
        T = np.tile(np.eye(4), (len(left), 1, 1))
        T[:, :3, :3] = slerp_matrices(T_left[:, :3, :3], T_right[:, :3, :3], frac)
        T[:, :3, 3] = T_left[:, :3, 3] + frac[:, None] * (T_right[:, :3, 3] - T_left[:, :3, 3])
        out[valid] = T
        return out, valid


    def window(self, lo_ns: int, hi_ns: int) -> PoseTrack:
        """The poses needed to interpolate anywhere in [lo_ns, hi_ns]: the bracketing ones plus one
        more on each side (for the end segments), as a track of its own."""
        return _window_of(self.stamps_ns, self.T_parent_child, lo_ns, hi_ns, self.parent, self.child)


class GrowingTrack:
    """A pose track that grows as pose messages stream in; old poses can be pruned.

    Poses arriving out of stamp order are inserted in place; a repeated stamp keeps the first pose.
    """

    def __init__(self, parent: str = "", child: str = "") -> None:
        self.parent, self.child = parent, child
        self._stamps = np.zeros(0, dtype=np.int64)
        self._T = np.zeros((0, 4, 4))
        self._new_stamps: list[int] = []
        self._new_T: list[Array] = []

    def append(self, stamp_ns: int, T_parent_child: Array) -> None:
        self._new_stamps.append(int(stamp_ns))
        self._new_T.append(T_parent_child)

    def _flush(self) -> None:
        if not self._new_stamps:
            return
        stamps = np.concatenate([self._stamps, np.asarray(self._new_stamps, dtype=np.int64)])
        T = np.concatenate([self._T, np.stack(self._new_T)])
        self._new_stamps, self._new_T = [], []
        if np.any(np.diff(stamps) <= 0):
            order = np.argsort(stamps, kind="stable")
            stamps, T = stamps[order], T[order]
            first = np.ones(len(stamps), dtype=bool)
            first[1:] = stamps[1:] != stamps[:-1]
            stamps, T = stamps[first], T[first]
        self._stamps, self._T = stamps, T

    @property
    def latest_ns(self) -> int | None:
        latest = max(self._new_stamps) if self._new_stamps else None
        if len(self._stamps):
            latest = int(self._stamps[-1]) if latest is None else max(latest, int(self._stamps[-1]))
        return latest

    def __len__(self) -> int:
        self._flush()
        return len(self._stamps)

    def window(self, lo_ns: int, hi_ns: int) -> PoseTrack | None:
        """As :meth:`PoseTrack.window`; None while there is no pose."""
        self._flush()
        if not len(self._stamps):
            return None
        return _window_of(self._stamps, self._T, lo_ns, hi_ns, self.parent, self.child)

    def prune_before(self, stamp_ns: int) -> None:
        """Forget poses no query at or after ``stamp_ns`` needs."""
        self._flush()
        keep = max(int(np.searchsorted(self._stamps, stamp_ns, side="right")) - 2, 0)
        if keep:
            self._stamps, self._T = self._stamps[keep:], self._T[keep:]


def _window_of(stamps: NDArray[np.int64], T: Array, lo_ns: int, hi_ns: int, parent: str, child: str) -> PoseTrack:
    first = max(int(np.searchsorted(stamps, lo_ns, side="right")) - 2, 0)
    last = min(int(np.searchsorted(stamps, hi_ns, side="left")) + 2, len(stamps))
    first = min(first, max(last - 2, 0))
    return PoseTrack(stamps[first:last], T[first:last], parent, child)


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _pose_matrix(pose: Any) -> Array:
    p, q = pose.position, pose.orientation
    return poses_from_tq(np.array([[p.x, p.y, p.z]]), _unit(q))[0]


def _transform_matrix(tf: Any) -> Array:
    p, q = tf.translation, tf.rotation
    return poses_from_tq(np.array([[p.x, p.y, p.z]]), _unit(q))[0]


def _unit(q: Any) -> Array:
    v = np.array([[q.x, q.y, q.z, q.w]], dtype=np.float64)
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n < 1e-9:
        raise BagError(f"quaternion {v.ravel().tolist()} is not a rotation")
    return v / n


def _tq_matrix(tq: Array) -> Array:
    """4x4 transform of position + unit quaternion xyzw (7,); the closed form, per message (scipy's
    per-call overhead is larger than the arithmetic)."""
    x, y, z, w = tq[3:]
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = tq[:3]
    return T


_HAS_CHILD = {ODOMETRY: True, TRANSFORM_STAMPED: True, POSE_STAMPED: False, POSE_COV_STAMPED: False}


def pose_from_raw(raw: bytes | memoryview, msgtype: str, is_ros2: bool) -> tuple[int, str, str, Array]:
    """``(stamp_ns, parent, child, tq)`` parsed from a serialised Odometry, PoseStamped,
    PoseWithCovarianceStamped or TransformStamped; ``tq`` (7,) is position then unit quaternion
    xyzw (child is "" where the type has none).

    All four start with a Header, then (Odometry, TransformStamped) the child frame string, then the
    pose as 3 + 4 float64 (position or translation, quaternion xyzw), which is all that is read:
    deserialising whole messages costs far more. ROS1 is packed little-endian (Header = seq, sec,
    nsec, frame_id); CDR follows a 4-byte encapsulation header, with strings NUL-terminated and
    values aligned to their size from the end of that header.
    """
    if msgtype not in _HAS_CHILD:
        raise BagError(f"message type {msgtype} is not a pose (expected one of {', '.join(POSE_TYPES)})")
    try:
        if is_ros2:
            body, order = memoryview(raw)[4:], "<" if raw[1] == 1 else ">"
            sec, nsec = struct.unpack_from(order + "iI", body, 0)
            offset = 8
        else:
            body, order = memoryview(raw), "<"
            sec, nsec = struct.unpack_from("<II", body, 4)
            offset = 12
        names = []
        for _ in range(2 if _HAS_CHILD[msgtype] else 1):
            if is_ros2:
                offset += -offset % 4
            (length,) = struct.unpack_from(order + "I", body, offset)
            text = bytes(body[offset + 4:offset + 4 + length])
            names.append((text.rstrip(b"\0") if is_ros2 else text).decode("utf-8", "replace"))
            offset += 4 + length
        if is_ros2:
            offset += -offset % 8
        values = np.frombuffer(body, dtype=order + "f8", count=7, offset=offset)
    except (struct.error, ValueError, IndexError) as err:
        raise BagError(f"a {msgtype} message of {len(raw)} bytes is truncated ({err})") from err
    q = values[3:]
    norm = math.hypot(*q)  # np.linalg.norm dispatches to BLAS: slow for one 4-vector
    if not np.isfinite(values).all() or norm < 1e-9:
        raise BagError(f"a {msgtype} message holds a non-finite pose or a zero quaternion: {values.tolist()}")
    tq = np.concatenate([values[:3], q / norm])
    return int(sec) * 1_000_000_000 + int(nsec), names[0], names[1] if len(names) > 1 else "", tq


def _strip(frame: str) -> str:
    return frame.lstrip("/")


class PoseSource:
    """Poses of one bag topic, extracted from raw messages; a tf topic gives one parent -> child edge
    (stored either way round: child -> parent is inverted)."""

    def __init__(self, bag: Bag, topic: str, parent: str | None = None, child: str | None = None) -> None:
        self.bag, self.topic = bag, bag.resolve_topic(topic, POSE_TYPES, "pose")
        self.msgtype = bag.topics[self.topic]
        self.source = f"{bag.path}: {self.topic}"
        if self.msgtype == TF_MESSAGE and (not parent or not child):
            raise BagError(f"{self.source} is a tf topic: give the parent and child frames (--parent/--child)")
        self.parent, self.child = _strip(parent or ""), _strip(child or "")
        self._edges: set[tuple[str, str]] = set()

    def poses(self, raw: bytes) -> list[tuple[int, Array]]:
        """``(stamp_ns, T_parent_child)`` in one raw message (several or none for tf)."""
        if self.msgtype != TF_MESSAGE:
            try:
                stamp, p, c, tq = pose_from_raw(raw, self.msgtype, self.bag.is_ros2)
            except BagError as err:
                raise BagError(f"{self.source}: {err}") from err
            self.parent, self.child = _strip(p), _strip(c) or self.child
            return [(stamp, _tq_matrix(tq))]
        out = []
        for tf in self.bag.deserialize(raw, self.msgtype, self.topic).transforms:
            edge = (_strip(tf.header.frame_id), _strip(tf.child_frame_id))
            self._edges.add(edge)
            if edge == (self.parent, self.child):
                out.append((_stamp_ns(tf.header.stamp), _transform_matrix(tf.transform)))
            elif edge == (self.child, self.parent):
                out.append((_stamp_ns(tf.header.stamp), invert(_transform_matrix(tf.transform))))
        return out

    def nothing_found(self) -> BagError:
        """The error for a topic that gave no pose."""
        if self.msgtype == TF_MESSAGE:
            listed = ", ".join(f"{a}->{b}" for a, b in sorted(self._edges)) or "none"
            return BagError(f"{self.source}: no transform {self.parent}->{self.child} (transforms present: {listed})")
        return BagError(f"{self.source}: topic has no messages")


def read_pose_track(bag: Bag, topic: str, parent: str | None = None, child: str | None = None) -> PoseTrack:
    """The whole pose track of ``topic`` in ``bag``; a tf topic needs ``parent`` and ``child``."""
    source = PoseSource(bag, topic, parent, child)
    stamps: list[int] = []
    poses: list[Array] = []
    for _, _, raw in bag.messages([source.topic]):
        for stamp, T in source.poses(raw):
            stamps.append(stamp)
            poses.append(T)
    if not stamps:
        raise source.nothing_found()
    return PoseTrack.from_unsorted(stamps, np.stack(poses), source.parent, source.child, source.source)


class StaticTransforms:
    """The tree of ``/tf_static`` transforms; :meth:`lookup` chains edges either way round."""

    def __init__(self, edges: Iterable[tuple[str, str, Array]] = ()) -> None:
        self._edges: dict[str, dict[str, Array]] = {}
        for parent, child, T in edges:
            self.add(parent, child, T)

    def add(self, parent: str, child: str, T_parent_child: ArrayLike) -> None:
        T = np.asarray(T_parent_child, dtype=np.float64)
        p, c = _strip(parent), _strip(child)
        self._edges.setdefault(p, {})[c] = T
        self._edges.setdefault(c, {})[p] = invert(T)

    @property
    def frames(self) -> list[str]:
        return sorted(self._edges)

    def lookup(self, target: str, source: str) -> Array | None:
        """``T_target_source`` through the tree, or None when the frames are not connected."""
        a, b = _strip(target), _strip(source)
        if a == b:
            return np.eye(4)
        seen = {a: np.eye(4)}
        queue = deque([a])
        while queue:
            frame = queue.popleft()
            for nxt, T in self._edges.get(frame, {}).items():
                if nxt not in seen:
                    seen[nxt] = seen[frame] @ T  # T_target_next = T_target_frame @ T_frame_next
                    if nxt == b:
                        return seen[nxt]
                    queue.append(nxt)
        return None

    def to_list(self) -> list[dict[str, Any]]:
        """Every edge once, for dataset.yaml."""
        out, done = [], set()
        for p, children in sorted(self._edges.items()):
            for c, T in sorted(children.items()):
                if (c, p) in done:
                    continue
                done.add((p, c))
                out.append({"parent": p, "child": c, "T_parent_child": np.round(T, 12).tolist()})
        return out


def read_static_transforms(bag: Bag, topic: str = "/tf_static") -> StaticTransforms:
    """All transforms of ``topic`` (empty when the bag has none)."""
    tree = StaticTransforms()
    if topic not in bag.topics:
        return tree
    for _, _, msg in bag.read([topic]):
        for tf in msg.transforms:
            tree.add(tf.header.frame_id, tf.child_frame_id, _transform_matrix(tf.transform))
    return tree
