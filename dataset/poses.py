"""Pose tracks: read from bag pose topics or ``/tf``, interpolate (linear + SLERP), static transforms.

A :class:`PoseTrack` holds ``T_parent_child`` at strictly increasing header stamps. Interpolation
is linear in translation and SLERP in rotation (scipy ``Rotation``, per bracketing pair); within
``tolerance_ns`` outside the track the end segment continues at constant velocity; a query farther
out, or inside a gap longer than ``max_gap_ns``, is invalid (never extrapolated beyond that).
"""

from __future__ import annotations

import logging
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
        R_left = Rotation.from_matrix(T_left[:, :3, :3])
        delta = (R_left.inv() * Rotation.from_matrix(T_right[:, :3, :3])).as_rotvec()
        # SLERP: R_left * exp(frac * log(R_left^T R_right)); linear translation
        R = R_left * Rotation.from_rotvec(delta * frac[:, None])
        T = np.tile(np.eye(4), (len(left), 1, 1))
        T[:, :3, :3] = R.as_matrix()
        T[:, :3, 3] = T_left[:, :3, 3] + frac[:, None] * (T_right[:, :3, 3] - T_left[:, :3, 3])
        out[valid] = T
        return out, valid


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


def pose_from_msg(msg: Any, msgtype: str) -> tuple[int, str, str, Array]:
    """``(stamp_ns, parent, child, T_parent_child)`` of an Odometry, PoseStamped,
    PoseWithCovarianceStamped or TransformStamped message (child is "" where the type has none)."""
    stamp, parent = _stamp_ns(msg.header.stamp), str(msg.header.frame_id)
    if msgtype == ODOMETRY:
        return stamp, parent, str(msg.child_frame_id), _pose_matrix(msg.pose.pose)
    if msgtype == POSE_STAMPED:
        return stamp, parent, "", _pose_matrix(msg.pose)
    if msgtype == POSE_COV_STAMPED:
        return stamp, parent, "", _pose_matrix(msg.pose.pose)
    if msgtype == TRANSFORM_STAMPED:
        return stamp, parent, str(msg.child_frame_id), _transform_matrix(msg.transform)
    raise BagError(f"message type {msgtype} is not a pose (expected one of {', '.join(POSE_TYPES)})")


def _strip(frame: str) -> str:
    return frame.lstrip("/")


def read_pose_track(bag: Bag, topic: str, parent: str | None = None, child: str | None = None) -> PoseTrack:
    """The pose track of ``topic`` in ``bag``; a ``/tf``-type topic needs ``parent`` and ``child``.

    For tf, the edge may be stored either way round (child->parent is inverted).
    """
    msgtype = bag.topics[bag.resolve_topic(topic, POSE_TYPES, "pose")]
    stamps: list[int] = []
    poses: list[Array] = []
    frames = ("", "")
    source = f"{bag.path}: {topic}"
    if msgtype == TF_MESSAGE:
        if not parent or not child:
            raise BagError(f"{source} is a tf topic: give the parent and child frames (--parent/--child)")
        want, edges = (_strip(parent), _strip(child)), set()
        for _, _, msg in bag.read([topic]):
            for tf in msg.transforms:
                edge = (_strip(tf.header.frame_id), _strip(tf.child_frame_id))
                edges.add(edge)
                if edge == want:
                    stamps.append(_stamp_ns(tf.header.stamp))
                    poses.append(_transform_matrix(tf.transform))
                elif edge == want[::-1]:
                    stamps.append(_stamp_ns(tf.header.stamp))
                    poses.append(invert(_transform_matrix(tf.transform)))
        if not stamps:
            listed = ", ".join(f"{a}->{b}" for a, b in sorted(edges)) or "none"
            raise BagError(f"{source}: no transform {want[0]}->{want[1]} (transforms present: {listed})")
        frames = want
    else:
        for _, _, msg in bag.read([topic]):
            stamp, p, c, T = pose_from_msg(msg, msgtype)
            stamps.append(stamp)
            poses.append(T)
            frames = (_strip(p), _strip(c or (child or "")))
        if not stamps:
            raise BagError(f"{source}: topic has no messages")
    return PoseTrack.from_unsorted(stamps, np.stack(poses), frames[0], frames[1], source)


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
