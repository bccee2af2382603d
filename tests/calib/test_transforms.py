import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from fusionloc.calib import transforms as tf
from fusionloc.errors import GeometryError, InputError

finite = st.floats(-10, 10, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
rotvec = st.tuples(*(st.floats(-3.0, 3.0, allow_nan=False),) * 3).map(np.array)


@given(rotvec, vec3)
def test_rotvec_round_trip(rv, t):
    T = tf.from_rotvec(rv, t)
    tf.validate_transform(T)
    rv2, t2 = tf.to_rotvec(T)
    np.testing.assert_allclose(tf.from_rotvec(rv2, t2), T, atol=1e-9)


@given(rotvec, vec3)
def test_quaternion_round_trip_and_order(rv, t):
    T = tf.from_rotvec(rv, t)
    q_xyzw = tf.to_quat_xyzw(T)
    assert q_xyzw[3] >= 0
    np.testing.assert_allclose(tf.from_quat_xyzw(q_xyzw, t), T, atol=1e-9)
    q_wxyz = tf.quat_wxyz_from_xyzw(q_xyzw)
    assert q_wxyz[0] == q_xyzw[3]
    np.testing.assert_array_equal(tf.quat_xyzw_from_wxyz(q_wxyz), q_xyzw)


@given(rotvec, vec3, rotvec, vec3)
def test_compose_and_invert(rv1, t1, rv2, t2):
    T_a_b = tf.from_rotvec(rv1, t1)
    T_b_c = tf.from_rotvec(rv2, t2)
    T_a_c = tf.compose(T_a_b, T_b_c)
    p_c = np.array([[1.0, -2.0, 0.5]])
    np.testing.assert_allclose(tf.transform_points(T_a_c, p_c),
                               tf.transform_points(T_a_b, tf.transform_points(T_b_c, p_c)), atol=1e-9)
    np.testing.assert_allclose(tf.invert(T_a_b) @ T_a_b, np.eye(4), atol=1e-9)


@settings(max_examples=30)
@given(st.integers(1, 20), st.integers(0, 2**31))
def test_batched_tq_round_trip(n, seed):
    rng = np.random.default_rng(seed)
    t = rng.normal(size=(n, 3)) * 100
    q = Rotation.random(n, random_state=seed).as_quat()
    t2, q2 = tf.tq_from_poses(tf.poses_from_tq(t, q))
    np.testing.assert_allclose(t2, t)
    q = np.where(q[:, 3:] < 0, -q, q)
    np.testing.assert_allclose(q2, q, atol=1e-9)


def test_transform_error():
    T = tf.from_rotvec([0.0, 0.0, np.radians(2.0)], [0.1, 0.0, 0.0])
    rot_deg, trans_m = tf.transform_error(T, np.eye(4))
    assert rot_deg == pytest.approx(2.0)
    assert trans_m == pytest.approx(0.1)


def test_validation_rejects_bad_rotations():
    with pytest.raises(GeometryError, match="not orthonormal"):
        tf.validate_rotation(np.diag([1.0, 1.0, 1.1]), "R_cam_lidar")
    with pytest.raises(GeometryError, match="reflection"):
        tf.validate_rotation(np.diag([1.0, 1.0, -1.0]))
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(InputError, match="NaN"):
        tf.validate_transform(bad, "T_cam_lidar")
    with pytest.raises(InputError, match=r"T_cam_lidar: expected shape \(4,4\)"):
        tf.validate_transform(np.eye(3), "T_cam_lidar")
    with pytest.raises(InputError, match=r"points_xyz: expected shape \(N,3\)"):
        tf.transform_points(np.eye(4), np.zeros((5, 2)))
    with pytest.raises(InputError, match="zero"):
        tf.from_quat_xyzw([0.0, 0.0, 0.0, 0.0])
