"""Pose metrics, stamp association, Table 2 formatting and TUM round trips of filter output."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fusionloc.calib.transforms import from_rotvec
from fusionloc.dataset.tum import read_tum, write_tum
from fusionloc.errors import FilterError
from fusionloc.reloc.evaluate import evaluate_sequence, filter_warning, noise_matched_config
from fusionloc.reloc.metrics import (
    METRIC_KEYS,
    associate,
    check_poses,
    check_stamps,
    pose_errors,
    poses_from_tq_checked,
    summarize,
)
from fusionloc.reloc.particle_filter import FilterConfig, filter_sequence
from fusionloc.reloc.synthetic import biased_measurements, noisy_measurements, vehicle_trajectory
from fusionloc.reloc.table2 import SYSTEMS, format_table2


def test_pose_errors_on_hand_computed_cases() -> None:
    T_true = np.stack([np.eye(4), np.eye(4)])
    T_est = np.stack([from_rotvec([0, 0, np.pi / 2], [3.0, 4.0, 0.0]), from_rotvec([0.1, 0, 0], [0, 0, -2.0])])
    trans, rot = pose_errors(T_est, T_true)
    np.testing.assert_allclose(trans, [5.0, 2.0])
    np.testing.assert_allclose(rot, [90.0, np.degrees(0.1)])


def test_summary_values() -> None:
    summary = summarize([1.0, 2.0, 3.0, 4.0], [10.0, 20.0, 30.0, 40.0])
    assert tuple(summary) == METRIC_KEYS
    assert summary["frames"] == 4
    assert summary["translation_median_m"] == 2.5
    assert summary["translation_mean_m"] == 2.5
    assert summary["translation_p95_m"] == pytest.approx(3.85)
    assert summary["rotation_median_deg"] == 25.0
    assert summary["rotation_p95_deg"] == pytest.approx(38.5)


def test_association_within_tolerance_reports_unmatched() -> None:
    a = np.array([0, 100, 200, 300, 400]) * 1_000_000
    b = np.array([2, 98, 260, 305, 900]) * 1_000_000
    match = associate(a, b, 10_000_000)
    np.testing.assert_array_equal(match.index_a, [0, 1, 3])
    np.testing.assert_array_equal(match.index_b, [0, 1, 3])
    np.testing.assert_array_equal(match.unmatched_a_ns, [200_000_000, 400_000_000])
    np.testing.assert_array_equal(match.unmatched_b_ns, [260_000_000, 900_000_000])


def test_association_is_one_to_one() -> None:
    a = np.array([100, 104, 200, 300])
    b = np.array([103, 200, 300])
    match = associate(a, b, 5)
    np.testing.assert_array_equal(match.index_a, [1, 2, 3])  # 104 is nearer to 103 than 100 is
    np.testing.assert_array_equal(match.index_b, [0, 1, 2])


def test_association_with_too_few_matches_names_both() -> None:
    with pytest.raises(FilterError, match="pred.tum and gt.tum: only 0 of 3"):
        associate(np.array([0, 1, 2]), np.array([10**9, 2 * 10**9]), 1000, "pred.tum", "gt.tum")


@pytest.mark.parametrize(
    ("stamps", "message"),
    [([0, 5, 5, 9], "duplicate stamp 5"), ([0, 9, 5], "must increase"), ([7], "need at least 2"),
     ([0.5, 1.5], "integer nanoseconds")],
)
def test_bad_stamps(stamps: list[float], message: str) -> None:
    with pytest.raises(FilterError, match=message):
        check_stamps(np.array(stamps), "stamps")


def test_bad_poses() -> None:
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1, 0, 3] = np.nan
    with pytest.raises(FilterError, match="pred: pose 1 has NaN"):
        check_poses(T, "pred")
    with pytest.raises(FilterError, match="pred: 1 frame"):
        check_poses(np.eye(4)[None], "pred")
    with pytest.raises(FilterError, match=r"pred: expected shape \(N,4,4\)"):
        check_poses(np.zeros((3, 3, 3)), "pred")
    with pytest.raises(FilterError, match="3 poses but"):
        pose_errors(np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (2, 1, 1)))


def test_quaternion_inputs_are_checked() -> None:
    t = np.zeros((2, 3))
    with pytest.raises(FilterError, match="zero"):
        poses_from_tq_checked(t, [[0, 0, 0, 1], [0, 0, 0, 0]], "pred")
    with pytest.raises(FilterError, match="not unit"):
        poses_from_tq_checked(t, [[0, 0, 0, 1], [0, 0, 0, 3]], "pred")
    T = poses_from_tq_checked(t, [[0, 0, 0, 1], [0, 0, 1, 0]], "pred")
    np.testing.assert_allclose(T[1, :3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-12)


def test_evaluation_metrics_have_both_sections() -> None:
    stamps, T_true = vehicle_trajectory(40, rng=0)
    T_meas, _ = noisy_measurements(T_true, 0.5, 0.02, rng=1)
    ev = evaluate_sequence(stamps, T_meas, T_true, FilterConfig(particles=200, sigma_position_m=0.5), rng=2)
    metrics = ev.metrics()
    assert set(metrics) == {"raw", "pf"}
    assert all(tuple(m) == METRIC_KEYS and m["frames"] == 40 for m in metrics.values())
    raw_only = evaluate_sequence(stamps, T_meas, T_true)
    assert set(raw_only.metrics()) == {"raw"}
    assert raw_only.metrics()["raw"] == metrics["raw"]
    with pytest.raises(FilterError, match="40 poses for 39 stamps"):
        evaluate_sequence(stamps[:-1], T_meas, T_true)


def test_filter_output_tum_round_trip(tmp_path: Path) -> None:
    stamps, T_true = vehicle_trajectory(25, rng=3)
    out = filter_sequence(stamps, noisy_measurements(T_true, 0.2, 0.01, rng=4)[0], FilterConfig(particles=100), 5)
    write_tum(tmp_path / "pf.tum", stamps, out.T_world_cam)
    stamps_back, T_back = read_tum(tmp_path / "pf.tum")
    np.testing.assert_array_equal(stamps_back, stamps)
    trans, rot = pose_errors(T_back, out.T_world_cam)
    assert trans.max() < 1e-5 and rot.max() < 1e-5


def test_table2_markdown() -> None:
    results = {s.name: {"test1": (1.0 + i, 2.0 + i), "test2": (0.5, float("nan"))} for i, s in enumerate(SYSTEMS)}
    table = format_table2(results, ["test1", "test2"])
    lines = table.splitlines()
    assert lines[0] == ("| Method | test1 Error XYZ (m) | test2 Error XYZ (m) | test1 Error Q (deg) | "
                        "test2 Error Q (deg) |")
    assert lines[2] == "| PoseNet | 1.000 | 0.500 | 2.00 | - |"
    assert [line.split(" | ")[0] for line in lines[2:]] == [
        "| PoseNet", "| PoseNet+Depth", "| PoseNet+PF", "| Proposed"]
    with pytest.raises(FilterError, match="Proposed on split 'test3'"):
        format_table2({s.name: {"test3": (1.0, 1.0)} for s in SYSTEMS[:3]}, ["test3"])


def test_noise_matched_config_recovers_the_noise_scales() -> None:
    _, T_true = vehicle_trajectory(3000, rng=8)
    T_meas, _ = noisy_measurements(T_true, 0.8, np.radians(2.0), 0.05, rng=9)
    config = noise_matched_config(FilterConfig(particles=77), T_meas, T_true)
    assert config.particles == 77
    assert config.sigma_position_m == pytest.approx(0.8, rel=0.08)  # robust to the 5 % outliers
    # per-axis rotation noise σ gives quaternion-distance components of σ/2
    assert config.sigma_orientation == pytest.approx(np.radians(2.0) / 2, rel=0.08)
    assert config.gate_position_m == pytest.approx(4 * np.sqrt(2) * config.sigma_position_m)
    assert config.init_position_m == config.sigma_position_m
    assert config.position_noise_m == config.sigma_position_m


def _filtered_over_raw(stamps: np.ndarray, T_meas: np.ndarray, T_true: np.ndarray, config: FilterConfig,
                       seeds: range) -> np.ndarray:
    raw_m = np.median(pose_errors(T_meas, T_true)[0])
    return np.array([np.median(pose_errors(filter_sequence(stamps, T_meas, config, rng=k).T_world_cam, T_true)[0])
                     for k in seeds]) / raw_m


def test_matched_position_random_walk_keeps_the_filter_from_drifting() -> None:
    # white noise with 5 % outliers: without the random walk some filter seeds end at 1.3-1.9x raw
    stamps, T_true = vehicle_trajectory(300, rng=12)
    T_meas, _ = noisy_measurements(T_true, 3.0, np.radians(0.03), 0.05, rng=13)
    matched = noise_matched_config(FilterConfig(particles=1000), T_meas, T_true)
    assert _filtered_over_raw(stamps, T_meas, T_true, matched, range(3)).max() < 0.75
    # a bias that persists for about 1.5 s, like a CNN's: the filter must not make it worse
    stamps, T_true = vehicle_trajectory(300, rng=22)
    T_meas = biased_measurements(stamps, T_true, 3.0, 1.5, 0.5, rng=32)
    _, T_held = vehicle_trajectory(300, rng=42)
    matched = noise_matched_config(FilterConfig(particles=1000), biased_measurements(stamps, T_held, 3.0, 1.5, 0.5,
                                                                                     rng=52), T_held)
    assert _filtered_over_raw(stamps, T_meas, T_true, matched, range(4)).max() < 1.1


def test_matched_orientation_sigma_has_a_floor_that_keeps_the_filter_useful() -> None:
    from fusionloc.reloc.evaluate import MIN_SIGMA_ORIENTATION

    stamps, T_true = vehicle_trajectory(200, rng=12)
    T_meas, _ = noisy_measurements(T_true, 1.5, np.radians(0.03), rng=13)  # sharp orientation, metre positions
    matched = noise_matched_config(FilterConfig(particles=1000), T_meas, T_true)
    assert matched.sigma_orientation == MIN_SIGMA_ORIENTATION
    filtered = filter_sequence(stamps, T_meas, matched, rng=2)
    raw_m = np.median(pose_errors(T_meas, T_true)[0])
    assert np.median(pose_errors(filtered.T_world_cam, T_true)[0]) < 0.9 * raw_m  # 1.9-3x raw_m without the floor
    assert np.median(filtered.ess) > 100


def test_filter_warning_when_sigma_is_too_small() -> None:
    stamps, T_true = vehicle_trajectory(60, rng=10)
    T_meas, _ = noisy_measurements(T_true, 3.0, 0.05, rng=11)
    small = FilterConfig(particles=100, sigma=0.1, gate_position_m=5.0)
    warning = filter_warning(filter_sequence(stamps, T_meas, small, rng=1), small)
    assert warning is not None and "--sigma-from" in warning
    matched = noise_matched_config(FilterConfig(particles=100), T_meas, T_true)
    assert filter_warning(filter_sequence(stamps, T_meas, matched, rng=1), matched) is None
