"""Vectorised unit-quaternion math in x y z w order (scipy's and TUM's), plain numpy.

The particle filter runs these on (N,4) arrays every frame, so they avoid scipy ``Rotation``
objects; the transform helpers of :mod:`fusionloc.calib.transforms` remain the reference for
single poses. Rotation vectors are axis * angle in radians.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusionloc.calib.transforms import check_finite, check_shape
from fusionloc.errors import FilterError

Array = NDArray[np.float64]

UNIT_TOL = 1e-3  # |‖q‖ - 1| accepted as unit
TINY = 1e-300  # floor for vector norms in divisions


def check_unit_quat_xyzw(quat_xyzw: ArrayLike, name: str, tol: float = UNIT_TOL) -> Array:
    """Return ``quat_xyzw`` (N,4) as float64 after checking it is finite, non-zero and unit norm."""
    q = check_finite(check_shape(quat_xyzw, (None, 4), name), name)
    norms = np.linalg.norm(q, axis=1)
    if np.any(norms < 1e-12):
        raise FilterError(f"{name}: quaternion {int(np.argmin(norms))} is zero")
    bad = np.flatnonzero(np.abs(norms - 1.0) > tol)
    if bad.size:
        raise FilterError(f"{name}: quaternion {int(bad[0])} is not unit (norm {norms[bad[0]]:.4f})")
    return q


def hemisphere(quat_xyzw: Array, ref_xyzw: Array | None = None) -> Array:
    """Flip quaternions (N,4) so that their dot product with ``ref_xyzw`` (4,) is >= 0 (default w >= 0)."""
    q = np.array(quat_xyzw, dtype=np.float64)
    dots = q[:, 3] if ref_xyzw is None else q @ ref_xyzw
    q[dots < 0] *= -1.0
    return q


def _quat_out(*leading: int) -> Array:
    """Uninitialised quaternions (..., 4) stored component-major, so each component is contiguous."""
    if len(leading) == 1:
        return np.empty((4, leading[0])).T
    return np.moveaxis(np.empty((4, *leading)), 0, -1)


def multiply(a_xyzw: Array, b_xyzw: Array) -> Array:
    """Hamilton product ``a ⊗ b`` of quaternions (N,4) or (4,) broadcast; rotation ``R(a) R(b)``."""
    ax, ay, az, aw = a_xyzw[..., 0], a_xyzw[..., 1], a_xyzw[..., 2], a_xyzw[..., 3]
    bx, by, bz, bw = b_xyzw[..., 0], b_xyzw[..., 1], b_xyzw[..., 2], b_xyzw[..., 3]
    out = _quat_out(*np.broadcast_shapes(a_xyzw.shape, b_xyzw.shape)[:-1])
    out[..., 0] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 1] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 2] = aw * bz + ax * by - ay * bx + az * bw
    out[..., 3] = aw * bw - ax * bx - ay * by - az * bz
    return out


def right_matrix(b_xyzw: Array) -> Array:
    """4x4 matrix M(b) with ``multiply(a, b) == (M(b) @ a.T).T``: right multiplication by one quaternion."""
    bx, by, bz, bw = b_xyzw
    return np.array([[bw, bz, -by, bx], [-bz, bw, bx, by], [by, -bx, bw, bz], [-bx, -by, -bz, bw]])


def conjugate(quat_xyzw: Array) -> Array:
    """Inverse of unit quaternions (..., 4)."""
    return quat_xyzw * np.array([-1.0, -1.0, -1.0, 1.0])


def exp_rotvec(rotvec: Array) -> Array:
    """Unit quaternions (N,4) of rotation vectors (N,3): [sin(θ/2) axis, cos(θ/2)]."""
    theta = np.sqrt(np.einsum("ij,ij->i", rotvec, rotvec))
    # sin(θ/2)/θ has no cancellation near 0; the floor only avoids 0/0 (and gives the limit 1/2)
    safe = np.maximum(theta, TINY)
    scale = np.sin(0.5 * safe) / safe
    out = _quat_out(len(rotvec))
    out[:, :3] = rotvec * scale[:, None]
    out[:, 3] = np.cos(0.5 * theta)
    return out


def log_rotvec(quat_xyzw: Array) -> Array:
    """Rotation vectors (N,3), angle in [0, π], of unit quaternions (N,4)."""
    v, w = quat_xyzw[:, :3], quat_xyzw[:, 3]
    # θ = 2 atan2(|v|, |w|) on the w >= 0 hemisphere; θ / |v| -> 2 / |w| as |v| -> 0 (floor avoids 0/0)
    s = np.maximum(np.sqrt(np.einsum("ij,ij->i", v, v)), TINY)
    scale = np.copysign(2.0 * np.arctan2(s, np.abs(w)) / s, w)
    return v * scale[:, None]


def to_matrix(quat_xyzw: Array) -> Array:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4)."""
    x, y, z, w = quat_xyzw[..., 0], quat_xyzw[..., 1], quat_xyzw[..., 2], quat_xyzw[..., 3]
    R = np.empty((*quat_xyzw.shape[:-1], 3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def from_matrix(R: Array) -> Array:
    """Unit quaternion (4,) with w >= 0 of one rotation matrix (3,3) (Shepperd's method)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    diag = (R[0, 0], R[1, 1], R[2, 2])
    k = int(np.argmax((tr, *diag)))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], 0.25 * s * s]) / s
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([0.25 * s * s, R[0, 1] + R[1, 0], R[0, 2] + R[2, 0], R[2, 1] - R[1, 2]]) / s
    elif k == 2:
        s = 2.0 * np.sqrt(1.0 - R[0, 0] + R[1, 1] - R[2, 2])
        q = np.array([R[0, 1] + R[1, 0], 0.25 * s * s, R[1, 2] + R[2, 1], R[0, 2] - R[2, 0]]) / s
    else:
        s = 2.0 * np.sqrt(1.0 - R[0, 0] - R[1, 1] + R[2, 2])
        q = np.array([R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 0.25 * s * s, R[1, 0] - R[0, 1]]) / s
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def average(quat_xyzw: Array, weights: Array | None = None) -> Array:
    """Weighted average (4,) of unit quaternions (N,4), w >= 0.

    Markley et al. 2007, eq. 13: the eigenvector of M = Σ wᵢ qᵢ qᵢᵀ with the largest eigenvalue;
    it minimises Σ wᵢ ‖R(q) - R(qᵢ)‖_F² and is immune to the sign of each qᵢ.
    """
    q = np.asarray(quat_xyzw, dtype=np.float64)
    M = q.T @ q if weights is None else (q.T * weights) @ q
    _, vecs = np.linalg.eigh(M)
    mean = vecs[:, -1]
    return -mean if mean[3] < 0 else mean


def min_abs_dot(angle_deg: float) -> float:
    """cos(θ/2) of θ = ``angle_deg`` (capped at 180°): two unit quaternions are within θ of each other
    exactly when |⟨q₁, q₂⟩| is at least this."""
    return math.cos(math.radians(min(angle_deg, 180.0)) / 2.0)


def angle_error_deg(q_est_xyzw: ArrayLike, q_true_xyzw: ArrayLike) -> Array:
    """Rotation error (N,) in degrees, 2·acos(|⟨q̂, q⟩|), of unit quaternions (N,4)."""
    a = np.asarray(q_est_xyzw, dtype=np.float64)
    b = np.asarray(q_true_xyzw, dtype=np.float64)
    dots = np.abs(np.einsum("...i,...i->...", a, b))
    return np.degrees(2.0 * np.arccos(np.clip(dots, 0.0, 1.0)))
