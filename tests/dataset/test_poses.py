"""Pose tracks: SLERP interpolation against analytic motion, tolerances, real /tf bags, export-poses."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusionloc.calib.transforms import from_rotvec, transform_error
from fusionloc.dataset.bagread import Bag
from fusionloc.dataset.deskew import deskew_points, point_times_ns
from fusionloc.dataset.poses import GrowingTrack, PoseTrack, read_pose_track, read_static_transforms
from fusionloc.dataset.tum import read_tum
from fusionloc.errors import FormatError, InputError
from fusionloc.tools import export_poses


def _screw(t_s: np.ndarray) -> np.ndarray:
    """Constant-rate rotation about a fixed axis with linear translation: SLERP + lerp are exact."""
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    return np.stack([from_rotvec(axis * 0.7 * t, np.array([1.0, -2.0, 0.5]) * t + [3, 4, 5]) for t in t_s])


def test_interpolation_is_exact_for_screw_motion():
    stamps = np.arange(0, 2_000_000_000, 100_000_000, dtype=np.int64)
    track = PoseTrack(stamps, _screw(stamps * 1e-9))
    rng = np.random.default_rng(4)
    query = np.sort(rng.integers(0, stamps[-1], 50))
    T, ok = track.interpolate(query, tolerance_ns=0)
    assert ok.all()
    for got, want in zip(T, _screw(query * 1e-9), strict=True):
        deg, m = transform_error(got, want)
        assert deg < 1e-5 and m < 1e-9  # arccos resolution limits the angle


def test_interpolation_never_extrapolates_and_respects_gaps():
    stamps = np.array([0, 100, 200, 1200, 1300], dtype=np.int64) * 1_000_000
    track = PoseTrack(stamps, _screw(stamps * 1e-9))
    query = np.array([-60, -40, 50, 700, 1300, 1340, 1360], dtype=np.int64) * 1_000_000
    T, ok = track.interpolate(query, tolerance_ns=50_000_000, max_gap_ns=500_000_000)
    np.testing.assert_array_equal(ok, [False, True, True, False, True, True, False])
    assert np.isnan(T[~ok]).all()
    # within the tolerance the end segment continues at constant velocity (exact for screw motion)
    np.testing.assert_allclose(T[1], _screw(np.array([-0.04]))[0], atol=1e-9)
    np.testing.assert_allclose(T[5], _screw(np.array([1.34]))[0], atol=1e-9)


def test_track_validation_and_sorting():
    with pytest.raises(InputError, match="strictly increasing"):
        PoseTrack(np.array([0, 0]), np.stack([np.eye(4)] * 2))
    with pytest.raises(InputError, match=r"poses \(N,4,4\)"):
        PoseTrack(np.array([0, 1]), np.eye(4))
    T = _screw(np.array([0.2, 0.0, 0.1, 0.1]))
    track = PoseTrack.from_unsorted([200, 0, 100, 100], T)
    np.testing.assert_array_equal(track.stamps_ns, [0, 100, 200])
    np.testing.assert_allclose(track.T_parent_child[0], T[1])


def test_deskew_moves_points_to_target_time():
    stamps = np.arange(0, 1_000_000_000, 20_000_000, dtype=np.int64)
    track = PoseTrack(stamps, _screw(stamps * 1e-9))
    T_body_lidar = from_rotvec([0.1, 0.0, -0.2], [0.3, 0.1, 1.0])
    rng = np.random.default_rng(5)
    world = rng.normal(size=(200, 3)) * 10
    times = np.sort(rng.integers(300_000_000, 400_000_000, 200)) // 100_000 * 100_000 + 50_000
    T_world_lidar = _screw(times * 1e-9) @ T_body_lidar
    local = np.einsum("nij,nj->ni", np.linalg.inv(T_world_lidar)[:, :3, :3], world) + \
        np.linalg.inv(T_world_lidar)[:, :3, 3]
    target = 420_000_000
    moved = deskew_points(local, times, target, track, T_body_lidar, tolerance_ns=0)
    T_target = _screw(np.array([target * 1e-9]))[0] @ T_body_lidar
    want = (np.linalg.inv(T_target) @ np.c_[world, np.ones(200)].T).T[:, :3]
    np.testing.assert_allclose(moved, want, atol=1e-6)
    assert deskew_points(local, times, 5_000_000_000, track, T_body_lidar, tolerance_ns=0) is None


def test_point_time_units():
    np.testing.assert_array_equal(point_times_ns(np.array([0.0, 0.05]), 10**9), [10**9, 10**9 + 5 * 10**7])
    np.testing.assert_allclose(point_times_ns(np.array([0.05], np.float32), 0), [5 * 10**7], atol=10)
    np.testing.assert_array_equal(point_times_ns(np.array([0, 7], np.uint32), 10**9), [10**9, 10**9 + 7])
    absolute = point_times_ns(np.array([1_700_000_000.25]), 0)
    assert abs(int(absolute[0]) - 1_700_000_000_250_000_000) < 1000


@pytest.mark.parametrize("name", ["tf_example.bag", "tf_example"])
def test_real_tf_bags(shared_data, name):
    path = shared_data / "bags" / name
    with Bag(path) as bag:
        assert bag.message_count("/tf") == 517 and bag.message_count("/tf_static") == 1
        track = read_pose_track(bag, "/tf", "odom", "base_footprint")
        static = read_static_transforms(bag)
    assert (track.parent, track.child) == ("odom", "base_footprint")
    assert len(track) > 400 and np.all(np.diff(track.stamps_ns) > 0)
    assert static.lookup("base_footprint", "base_link") is not None
    R = track.T_parent_child[:, :3, :3]
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", R, R), np.tile(np.eye(3), (len(R), 1, 1)), atol=1e-9)
    # planar robot: the rotation is about z
    assert np.abs(Rotation.from_matrix(R).as_rotvec()[:, :2]).max() < 1e-6


def test_export_poses_real_bags_agree(shared_data, tmp_path, capsys):
    outs = []
    for name in ("tf_example.bag", "tf_example"):
        out = tmp_path / f"{name}.tum"
        assert export_poses.main([str(shared_data / "bags" / name), "--topic", "/tf", "--parent", "odom",
                                  "--child", "base_footprint", "-o", str(out)]) == 0
        outs.append(read_tum(out))
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    np.testing.assert_allclose(outs[0][1], outs[1][1], atol=1e-6)
    assert export_poses.main([str(shared_data / "bags" / "tf_example"), "--topic", "/tf", "--parent", "odom",
                              "--child", "base_footprint", "-o", str(tmp_path / "tf_example.bag.tum")]) == 1
    assert "--overwrite" in capsys.readouterr().err


def test_export_poses_errors_name_the_topic(shared_data, tmp_path, capsys):
    bag = str(shared_data / "bags" / "tf_example.bag")
    assert export_poses.main([bag, "--topic", "/odom", "-o", str(tmp_path / "x.tum")]) == 1
    err = capsys.readouterr().err
    assert "pose topic /odom not found" in err and "/tf (tf2_msgs/msg/TFMessage)" in err
    assert len(err.strip().splitlines()) == 1
    assert export_poses.main([bag, "--topic", "/tf", "-o", str(tmp_path / "x.tum")]) == 1
    assert "--parent/--child" in capsys.readouterr().err
    assert not (tmp_path / "x.tum").exists()


def test_growing_track_windows_match_the_full_track():
    stamps = np.arange(0, 3_000_000_000, 20_000_000, dtype=np.int64)
    poses = _screw(stamps * 1e-9)
    full = PoseTrack(stamps, poses)
    growing = GrowingTrack("map", "base")
    order = np.random.default_rng(6).permutation(len(stamps))  # out of stamp order
    for i in order:
        growing.append(int(stamps[i]), poses[i])
    growing.append(int(stamps[3]), poses[7])  # a repeated stamp keeps the first pose
    assert len(growing) == len(stamps) and growing.latest_ns == stamps[-1]
    query = np.array([-30, 5, 1234, 2999, 3030], dtype=np.int64) * 1_000_000
    for q in query:
        window = growing.window(int(q), int(q))
        assert len(window) <= 5
        a, ok_a = window.interpolate([q], 50_000_000, 500_000_000)
        b, ok_b = full.interpolate([q], 50_000_000, 500_000_000)
        assert ok_a[0] == ok_b[0]
        np.testing.assert_allclose(a[ok_a], b[ok_b], atol=1e-12)
    growing.prune_before(2_000_000_000)
    assert len(growing) < len(stamps) and growing.window(2_000_000_000, 2_000_000_000) is not None


def test_slerp_matrices_matches_scipy_including_large_angles():
    from scipy.spatial.transform import Slerp

    from fusionloc.dataset.poses import slerp_matrices

    rng = np.random.default_rng(11)
    R_a = Rotation.random(300, random_state=1)
    angles = np.r_[rng.uniform(0, 1e-7, 50), rng.uniform(0, 3.1, 200), rng.uniform(3.0, np.pi - 1e-4, 50)]
    axes = rng.normal(size=(300, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    R_b = R_a * Rotation.from_rotvec(axes * angles[:, None])
    frac = rng.uniform(-0.3, 1.3, 300)
    got = slerp_matrices(R_a.as_matrix(), R_b.as_matrix(), frac)
    inside = (frac >= 0) & (frac <= 1)
    for i in np.flatnonzero(inside)[:100]:
        want = Slerp([0.0, 1.0], Rotation.concatenate([R_a[i], R_b[i]]))([frac[i]]).as_matrix()[0]
        np.testing.assert_allclose(got[i], want, atol=1e-9)
    want_all = (R_a * Rotation.from_rotvec((R_a.inv() * R_b).as_rotvec() * frac[:, None])).as_matrix()
    np.testing.assert_allclose(got, want_all, atol=1e-9)


def test_read_tum_normalises_rounding_and_rejects_non_unit_quaternions(tmp_path):
    path = tmp_path / "poses.tum"
    path.write_text("1.0 0 0 0 0 0 0.7071 0.7071\n2.0 1 0 0 0 0 0 1\n")
    stamps, T = read_tum(path)
    assert stamps.tolist() == [1_000_000_000, 2_000_000_000]
    np.testing.assert_allclose(T[0, :3, :3] @ T[0, :3, :3].T, np.eye(3), atol=1e-12)
    # a quaternion that is not close to unit length is a wrong file (e.g. columns in another order)
    path.write_text("1.0 0 0 0 0 0 0 1\n2.0 1 2 3 0.5 0.5 0.5 0.2\n")
    with pytest.raises(FormatError, match=r"poses.tum: pose 1 has a quaternion of norm 0\.8888"):
        read_tum(path)
