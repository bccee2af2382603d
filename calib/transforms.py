"""Rigid transforms with frame-explicit names.

``T_a_b`` is a 4x4 homogeneous matrix mapping points expressed in frame ``b`` into frame ``a``:
``p_a = T_a_b @ p_b``; compose as ``T_a_c = T_a_b @ T_b_c``. Quaternions carry their component
order in the name (``quat_xyzw`` as scipy, ``quat_wxyz`` as the PoseNet manifest).
Pure numpy/scipy; no I/O.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from fusionloc.errors import GeometryError, InputError

Array = NDArray[np.float64]

ORTHONORMAL_TOL = 1e-6
# The camera optical frame (x right, y down, z forward) in a body or LiDAR frame (x forward, y left,
# z up), looking forward: ``R_body_optical`` columns are the optical axes in body coordinates.
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def check_shape(array: ArrayLike, shape: tuple[int | None, ...], name: str) -> Array:
    """Return ``array`` as float64, raising :class:`InputError` unless it has ``shape``.

    ``None`` in ``shape`` matches any length, e.g. ``(None, 3)`` for ``points_xyz (N,3)``.
    """
    arr = np.asarray(array, dtype=np.float64)
    ok = arr.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, arr.shape, strict=False))
    if not ok:
        want = "(" + ",".join("N" if s is None else str(s) for s in shape) + ")"
        raise InputError(f"{name}: expected shape {want}, got {arr.shape}")
    return arr


def check_finite(array: Array, name: str) -> Array:
    """Raise :class:`InputError` if ``array`` has NaN or inf."""
    if not np.all(np.isfinite(array)):
        raise InputError(f"{name}: contains NaN or inf")
    return array


def validate_rotation(R: ArrayLike, name: str = "R", tol: float = ORTHONORMAL_TOL) -> Array:
    """Return ``R`` (3,3) after checking it is finite, orthonormal and has det +1."""
    R = check_finite(check_shape(R, (3, 3), name), name)
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > tol:
        raise GeometryError(f"{name}: rotation is not orthonormal (|R R^T - I| = {err:.2e} > {tol:.0e})")
    det = np.linalg.det(R)
    if det < 0:
        raise GeometryError(f"{name}: rotation has det {det:+.3f}, expected +1 (a reflection)")
    return R


def validate_transform(T: ArrayLike, name: str = "T", tol: float = ORTHONORMAL_TOL) -> Array:
    """Return ``T`` (4,4) after checking rotation block, finite entries and last row [0 0 0 1]."""
    T = check_finite(check_shape(T, (4, 4), name), name)
    validate_rotation(T[:3, :3], f"{name} rotation", tol)
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > tol:
        raise GeometryError(f"{name}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    return T


def make_transform(R: ArrayLike, t: ArrayLike) -> Array:
    """4x4 transform from rotation ``R`` (3,3) and translation ``t`` (3,)."""
    T = np.eye(4)
    T[:3, :3] = check_shape(R, (3, 3), "R")
    T[:3, 3] = check_shape(t, (3,), "t")
    return T


def invert(T_a_b: ArrayLike) -> Array:
    """``T_b_a`` from ``T_a_b``, using R^T (exact for rigid transforms)."""
    T = check_shape(T_a_b, (4, 4), "T_a_b")
    R = T[:3, :3]
    T_inv = np.eye(4)
    T_inv[:3, :3] = R.T
    T_inv[:3, 3] = -R.T @ T[:3, 3]
    return T_inv


def compose(*transforms: ArrayLike) -> Array:
    """Product left to right: ``compose(T_a_b, T_b_c) == T_a_c``."""
    out = np.eye(4)
    for i, T in enumerate(transforms):
        out = out @ check_shape(T, (4, 4), f"transform {i}")
    return out


def transform_points(T_a_b: ArrayLike, points_b: ArrayLike) -> Array:
    """Map ``points_b`` (N,3) from frame b into frame a."""
    T = check_shape(T_a_b, (4, 4), "T_a_b")
    P = check_shape(points_b, (None, 3), "points_xyz")
    return P @ T[:3, :3].T + T[:3, 3]


def from_rotvec(rotvec: ArrayLike, t: ArrayLike = (0.0, 0.0, 0.0)) -> Array:
    """Transform from a rotation vector (axis * angle, rad) and translation (m)."""
    rv = check_shape(rotvec, (3,), "rotvec")
    return make_transform(Rotation.from_rotvec(rv).as_matrix(), t)


def to_rotvec(T: ArrayLike) -> tuple[Array, Array]:
    """(rotation vector (3,) in rad, translation (3,) in m) of ``T``."""
    T = check_shape(T, (4, 4), "T")
    return Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3].copy()


def _unit_quat(q: Array, name: str) -> Array:
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(~np.isfinite(q)) or np.any(n < 1e-12):
        raise InputError(f"{name}: quaternion is zero, NaN or inf")
    return q / n


def from_quat_xyzw(quat_xyzw: ArrayLike, t: ArrayLike = (0.0, 0.0, 0.0)) -> Array:
    """Transform from a quaternion (x, y, z, w; normalised here) and translation."""
    q = _unit_quat(check_shape(quat_xyzw, (4,), "quat_xyzw"), "quat_xyzw")
    return make_transform(Rotation.from_quat(q).as_matrix(), t)


def to_quat_xyzw(T: ArrayLike) -> Array:
    """Unit quaternion (x, y, z, w) of ``T``'s rotation, with w >= 0."""
    T = check_shape(T, (4, 4), "T")
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return -q if q[3] < 0 else q


def quat_wxyz_from_xyzw(quat_xyzw: ArrayLike) -> Array:
    """Reorder quaternions (..., 4) from x y z w to w x y z."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def quat_xyzw_from_wxyz(quat_wxyz: ArrayLike) -> Array:
    """Reorder quaternions (..., 4) from w x y z to x y z w."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def poses_from_tq(t_xyz: ArrayLike, quat_xyzw: ArrayLike) -> Array:
    """Stack of transforms (N,4,4) from translations (N,3) and quaternions (N,4, xyzw)."""
    t = check_shape(t_xyz, (None, 3), "t_xyz")
    q = _unit_quat(check_shape(quat_xyzw, (len(t), 4), "quat_xyzw"), "quat_xyzw")
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(q).as_matrix()
    T[:, :3, 3] = t
    return T


def tq_from_poses(T: ArrayLike) -> tuple[Array, Array]:
    """(translations (N,3), quaternions (N,4) xyzw with w >= 0) from transforms (N,4,4)."""
    T = check_shape(T, (None, 4, 4), "T")
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    q[q[:, 3] < 0] *= -1
    return T[:, :3, 3].copy(), q


def rotation_angle_rad(R_a: ArrayLike, R_b: ArrayLike) -> float:
    """Angle (rad) of the relative rotation ``R_a^T R_b`` (geodesic distance on SO(3))."""
    Ra = check_shape(R_a, (3, 3), "R_a")
    Rb = check_shape(R_b, (3, 3), "R_b")
    cos = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def transform_error(T_est: ArrayLike, T_true: ArrayLike) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres) between two transforms."""
    Te = check_shape(T_est, (4, 4), "T_est")
    Tt = check_shape(T_true, (4, 4), "T_true")
    rot_deg = np.degrees(rotation_angle_rad(Te[:3, :3], Tt[:3, :3]))
    return float(rot_deg), float(np.linalg.norm(Te[:3, 3] - Tt[:3, 3]))


def perturb(T: ArrayLike, rot_rad: ArrayLike, trans_m: ArrayLike) -> Array:
    """``T`` perturbed on the left by rotation vector ``rot_rad`` (3,) and translation ``trans_m`` (3,).

    ``perturb(T_cam_lidar, ...)`` moves the camera frame: ``T' = Exp(rot, trans) @ T``.
    """
    return from_rotvec(rot_rad, trans_m) @ check_shape(T, (4, 4), "T")
