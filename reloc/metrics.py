"""Pose-sequence metrics: per-frame errors, their summary, and stamp association.

Translation error is ‖t̂ - t‖ in metres; rotation error is 2·acos(|⟨q̂, q⟩|) in degrees, the
PoseNet convention. Pure numpy; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusionloc.calib.transforms import check_shape, poses_from_tq, tq_from_poses
from fusionloc.errors import FilterError, InputError
from fusionloc.reloc.quaternion import angle_error_deg, check_unit_quat_xyzw

Array = NDArray[np.float64]

METRIC_KEYS = (
    "frames",
    "translation_median_m",
    "translation_mean_m",
    "translation_p95_m",
    "rotation_median_deg",
    "rotation_mean_deg",
    "rotation_p95_deg",
)


def check_poses(T_world_cam: ArrayLike, name: str, min_frames: int = 2) -> Array:
    """Return poses (N,4,4) after checking shape, N >= ``min_frames`` and finite entries."""
    try:
        T = check_shape(T_world_cam, (None, 4, 4), name)
    except InputError as err:
        raise FilterError(str(err)) from err
    if len(T) < min_frames:
        raise FilterError(f"{name}: {len(T)} frame(s), need at least {min_frames}")
    bad = np.flatnonzero(~np.isfinite(T.reshape(len(T), -1)).all(axis=1))
    if bad.size:
        raise FilterError(f"{name}: pose {int(bad[0])} has NaN or inf")
    return T


def poses_from_tq_checked(t_xyz: ArrayLike, quat_xyzw: ArrayLike, name: str) -> Array:
    """Poses (N,4,4) from translations (N,3) and unit quaternions (N,4); zero or non-unit ones raise."""
    q = check_unit_quat_xyzw(quat_xyzw, f"{name} quat_xyzw")
    try:
        t = check_shape(t_xyz, (len(q), 3), f"{name} t_xyz")
    except InputError as err:
        raise FilterError(str(err)) from err
    if not np.all(np.isfinite(t)):
        raise FilterError(f"{name} t_xyz: contains NaN or inf")
    return poses_from_tq(t, q)


def check_stamps(stamps_ns: ArrayLike, name: str, min_frames: int = 2) -> NDArray[np.int64]:
    """Return stamps (N,) as int64 after checking N >= ``min_frames``, no duplicates, increasing."""
    stamps = np.asarray(stamps_ns)
    if stamps.ndim != 1:
        raise FilterError(f"{name}: expected stamps of shape (N,), got {stamps.shape}")
    if len(stamps) < min_frames:
        raise FilterError(f"{name}: {len(stamps)} stamp(s), need at least {min_frames}")
    if not np.issubdtype(stamps.dtype, np.integer):
        raise FilterError(f"{name}: stamps must be integer nanoseconds, got {stamps.dtype}")
    stamps = stamps.astype(np.int64)
    diffs = np.diff(stamps)
    if np.any(diffs == 0):
        i = int(np.flatnonzero(diffs == 0)[0]) + 1
        raise FilterError(f"{name}: duplicate stamp {int(stamps[i])} ns at frame {i}")
    if np.any(diffs < 0):
        i = int(np.flatnonzero(diffs < 0)[0]) + 1
        raise FilterError(f"{name}: stamps must increase, frame {i} ({int(stamps[i])} ns) goes back in time")
    return stamps


def pose_errors(T_est: ArrayLike, T_true: ArrayLike, name_est: str = "T_est",
                name_true: str = "T_true") -> tuple[Array, Array]:
    """Per-frame (translation error (N,) in m, rotation error (N,) in deg) of matching poses (N,4,4)."""
    Te = check_poses(T_est, name_est, min_frames=1)
    Tt = check_poses(T_true, name_true, min_frames=1)
    if len(Te) != len(Tt):
        raise FilterError(f"{name_est}: {len(Te)} poses but {name_true} has {len(Tt)}")
    t_est, q_est = tq_from_poses(Te)
    t_true, q_true = tq_from_poses(Tt)
    return np.linalg.norm(t_est - t_true, axis=1), angle_error_deg(q_est, q_true)


def summarize(translation_m: ArrayLike, rotation_deg: ArrayLike) -> dict[str, float | int]:
    """Summary with :data:`METRIC_KEYS` of per-frame errors (N,)."""
    t = np.asarray(translation_m, dtype=np.float64)
    r = np.asarray(rotation_deg, dtype=np.float64)
    if t.ndim != 1 or t.shape != r.shape or len(t) == 0:
        raise FilterError(f"errors: expected two equal non-empty (N,) arrays, got {t.shape} and {r.shape}")
    return {
        "frames": int(len(t)),
        "translation_median_m": float(np.median(t)),
        "translation_mean_m": float(np.mean(t)),
        "translation_p95_m": float(np.percentile(t, 95)),
        "rotation_median_deg": float(np.median(r)),
        "rotation_mean_deg": float(np.mean(r)),
        "rotation_p95_deg": float(np.percentile(r, 95)),
    }


@dataclass(frozen=True)
class Association:
    """Matched frame indices of two stamp sequences and the stamps left unmatched."""

    index_a: NDArray[np.intp]
    index_b: NDArray[np.intp]
    unmatched_a_ns: NDArray[np.int64]
    unmatched_b_ns: NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.index_a)


def associate(stamps_a_ns: ArrayLike, stamps_b_ns: ArrayLike, tolerance_ns: int,
              name_a: str = "a", name_b: str = "b") -> Association:
    """One-to-one nearest-stamp matches within ``tolerance_ns``; raises if fewer than 2 match."""
    a = check_stamps(stamps_a_ns, name_a, min_frames=1)
    b = check_stamps(stamps_b_ns, name_b, min_frames=1)
    if tolerance_ns < 0:
        raise FilterError(f"tolerance_ns: expected >= 0, got {tolerance_ns}")
    right = np.clip(np.searchsorted(b, a), 1, len(b) - 1) if len(b) > 1 else np.zeros(len(a), dtype=np.intp)
    left = np.maximum(right - 1, 0)
    nearest = np.where(np.abs(b[left] - a) <= np.abs(b[right] - a), left, right)
    gap = np.abs(b[nearest] - a)
    ok = gap <= tolerance_ns
    ia, ib, gaps = np.flatnonzero(ok), nearest[ok], gap[ok]
    # keep only the closest a for each b
    order = np.lexsort((gaps, ib))
    first = np.ones(len(order), dtype=bool)
    first[1:] = ib[order][1:] != ib[order][:-1]
    keep = np.sort(order[first])
    ia, ib = ia[keep], ib[keep]
    if len(ia) < 2:
        raise FilterError(
            f"{name_a} and {name_b}: only {len(ia)} of {len(a)} stamps match within "
            f"{tolerance_ns / 1e6:g} ms (first stamps {int(a[0])} and {int(b[0])} ns); need at least 2"
        )
    return Association(
        ia,
        ib,
        np.delete(a, ia),
        np.delete(b, ib),
    )
