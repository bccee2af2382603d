"""Particle filter and quaternion math: known trajectories, resampling, averaging, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from fusionloc.errors import FilterError
from fusionloc.reloc import quaternion as quat
from fusionloc.reloc.particle_filter import ANG, FilterConfig, ParticleFilter, filter_sequence, systematic_resample
from fusionloc.reloc.synthetic import noisy_measurements, vehicle_trajectory

# measurement noise of the synthetic regressor and the matching filter scales
POS_STD_M = 1.0
ROT_STD_RAD = np.radians(3.0)
MATCHED = dict(sigma_position_m=POS_STD_M, sigma_orientation=0.06, angular_velocity_noise_rad_s=0.05,
               init_velocity_m_s=5.0, particles=500)


def _median_position_error(T_est: np.ndarray, T_true: np.ndarray) -> float:
    return float(np.median(np.linalg.norm(T_est[:, :3, 3] - T_true[:, :3, 3], axis=1)))


def test_converges_on_a_straight_line() -> None:
    stamps = np.arange(80, dtype=np.int64) * 100_000_000
    T_true = np.tile(np.eye(4), (80, 1, 1))
    T_true[:, 0, 3] = 5.0 * stamps * 1e-9  # 5 m/s along x
    T_meas, _ = noisy_measurements(T_true, 0.3, 0.01, rng=1)
    out = filter_sequence(stamps, T_meas, FilterConfig(sigma_position_m=0.3, sigma_orientation=0.02), rng=2)
    late = slice(40, None)
    raw = _median_position_error(T_meas[late], T_true[late])
    assert _median_position_error(out.T_world_cam[late], T_true[late]) < 0.75 * raw
    velocity = np.diff(out.T_world_cam[late, 0, 3]) / 0.1
    assert abs(np.median(velocity) - 5.0) < 0.5
    assert out.events[0] == "init"


def test_beats_raw_measurements_with_noise_and_outliers() -> None:
    stamps, T_true = vehicle_trajectory(200, rng=3)
    T_meas, outliers = noisy_measurements(T_true, POS_STD_M, ROT_STD_RAD, 0.05, rng=4)
    out = filter_sequence(stamps, T_meas, FilterConfig(**MATCHED, gate_position_m=3.0), rng=5)
    raw = _median_position_error(T_meas, T_true)
    filtered = _median_position_error(out.T_world_cam, T_true)
    assert filtered < 0.7 * raw
    rot_raw = np.median(quat.angle_error_deg(*_quats(T_meas, T_true)))
    rot_pf = np.median(quat.angle_error_deg(*_quats(out.T_world_cam, T_true)))
    assert rot_pf < rot_raw
    assert out.event_counts().get("outlier", 0) >= int(outliers.sum()) // 2


def _quats(T_a: np.ndarray, T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (Rotation.from_matrix(T_a[:, :3, :3]).as_quat(), Rotation.from_matrix(T_b[:, :3, :3]).as_quat())


def test_recovers_after_a_kidnap_jump() -> None:
    stamps, T_true = vehicle_trajectory(160, rng=6)
    T_true[80:, :3, 3] += [40.0, -25.0, 0.0]  # the robot is carried away
    T_meas, _ = noisy_measurements(T_true, 0.5, 0.02, rng=7)
    config = FilterConfig(**{**MATCHED, "sigma_position_m": 0.5}, recovery_after=4)
    out = filter_sequence(stamps, T_meas, config, rng=8)
    after = out.events[80:90]
    assert any("reseed" in e for e in after), after
    assert all("outlier" in e for e in out.events[80:83])
    err = np.linalg.norm(out.T_world_cam[:, :3, 3] - T_true[:, :3, 3], axis=1)
    assert np.median(err[100:]) < 1.0


def test_a_reseed_does_not_keep_the_spin_of_a_lost_filter() -> None:
    # a filter that took a turned outlier's spin (1 rad/s of yaw on a straight drive): the right
    # measurements are outliers to it until it re-seeds, and after one re-seed it must follow them
    n, dt_ns = 40, 400_000_000
    stamps = np.arange(n, dtype=np.int64) * dt_ns
    T_true = np.tile(np.eye(4), (n, 1, 1))
    T_true[:, 0, 3] = 5.0 * stamps * 1e-9
    pf = ParticleFilter(FilterConfig(sigma_position_m=0.3, sigma_orientation=0.02, gate_orientation_deg=10.0,
                                     recovery_after=3, particles=500), rng=3)
    pf.step(T_true[0], int(stamps[0]))
    pf.state[ANG] = np.array([[0.0], [0.0], [1.0]])  # rad/s
    results = [pf.step(T, int(stamp)) for T, stamp in zip(T_true[1:], stamps[1:], strict=True)]
    events = [r.events for r in results]
    first = next(i for i, e in enumerate(events) if "reseed" in e)
    assert first < 5, events
    assert not any("reseed" in e or "outlier" in e for e in events[first + 1:]), events
    T_est = np.stack([r.T_world_cam for r in results])
    err_deg = quat.angle_error_deg(*_quats(T_est, T_true[1:]))
    assert np.all(err_deg[first:] < 10.0), np.round(err_deg, 1)  # within the gate


def test_degenerate_weights_are_reported_and_recovered() -> None:
    config = FilterConfig(particles=200, sigma=0.01, gate_position_m=1e6, gate_orientation_deg=180.0,
                          recovery_after=2)
    pf = ParticleFilter(config, rng=0)
    pf.step(np.eye(4), 0)
    far = np.eye(4)
    far[:3, 3] = [50.0, 0.0, 0.0]  # exp(-50² / 2·0.01²) underflows for every particle
    first = pf.step(far, 100_000_000)
    second = pf.step(far, 200_000_000)
    assert first.events == ("degenerate",)
    assert second.events == ("degenerate", "reseed")
    assert np.linalg.norm(second.T_world_cam[:3, 3] - far[:3, 3]) < 1.0
    assert np.all(np.isfinite(second.covariance))


def test_missing_and_nan_measurements_predict_only() -> None:
    pf = ParticleFilter(FilterConfig(particles=300, sigma_position_m=0.1, sigma_orientation=0.02), rng=1)
    for k in range(30):
        T = np.eye(4)
        T[0, 3] = 2.0 * k * 0.1
        pf.step(T, k * 100_000_000)
    missing = pf.step(None, 30 * 100_000_000)
    nan = pf.step(np.full((4, 4), np.nan), 31 * 100_000_000)
    assert missing.events == ("predict",) and nan.events == ("predict",)
    # the constant-velocity model carries the estimate on at about 2 m/s
    assert nan.T_world_cam[0, 3] == pytest.approx(6.2, abs=0.3)
    assert nan.covariance[0, 0] > 0


def test_waits_for_the_first_measurement() -> None:
    pf = ParticleFilter(FilterConfig(particles=10), rng=0)
    result = pf.step(None, 0)
    assert result.event == "waiting" and np.all(np.isnan(result.T_world_cam))
    assert pf.step(np.eye(4), 1).event == "init"


def test_same_seed_same_output_different_seed_differs() -> None:
    stamps, T_true = vehicle_trajectory(30, rng=0)
    T_meas, _ = noisy_measurements(T_true, 0.5, 0.02, rng=1)
    config = FilterConfig(particles=100)
    a = filter_sequence(stamps, T_meas, config, rng=42)
    b = filter_sequence(stamps, T_meas, config, rng=42)
    c = filter_sequence(stamps, T_meas, config, rng=43)
    np.testing.assert_array_equal(a.T_world_cam, b.T_world_cam)
    assert a.events == b.events
    assert not np.array_equal(a.T_world_cam, c.T_world_cam)


def test_covariance_is_symmetric_positive_semidefinite() -> None:
    pf = ParticleFilter(FilterConfig(particles=400, init_position_m=0.3, init_orientation_rad=0.1), rng=2)
    result = pf.step(np.eye(4), 0)
    cov = result.covariance
    assert cov.shape == (6, 6)
    np.testing.assert_allclose(cov, cov.T, atol=1e-12)
    assert np.linalg.eigvalsh(cov).min() > -1e-12
    # the initial spread is recovered: 0.3 m per axis, 0.1 rad per rotation axis
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), [0.3] * 3 + [0.1] * 3, rtol=0.2)


def test_stamps_must_increase() -> None:
    pf = ParticleFilter(FilterConfig(particles=10), rng=0)
    pf.step(np.eye(4), 100)
    with pytest.raises(FilterError, match="stamp_ns"):
        pf.step(np.eye(4), 100)


@pytest.mark.parametrize(
    ("field", "value"),
    [("particles", 1), ("sigma", 0.0), ("resample", "never"), ("reseed_fraction", 0.0),
     ("velocity_noise_m_s", -1.0), ("sigma_position_m", float("nan")), ("recovery_after", 0)],
)
def test_bad_config_names_the_field(field: str, value: object) -> None:
    with pytest.raises(FilterError, match=field):
        FilterConfig(**{field: value})


def test_config_round_trip_and_unknown_field() -> None:
    config = FilterConfig(particles=50, sigma_position_m=2.0)
    assert FilterConfig.from_dict(config.to_dict()) == config
    with pytest.raises(FilterError, match="sigmaa"):
        FilterConfig.from_dict({"sigmaa": 1.0})


def test_measurement_shape_is_checked() -> None:
    pf = ParticleFilter(FilterConfig(particles=10), rng=0)
    with pytest.raises(Exception, match="T_world_cam_meas"):
        pf.step(np.eye(3), 0)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=2, max_size=60).filter(lambda w: sum(w) > 1e-6),
       st.integers(0, 2**31 - 1))
def test_systematic_resampling_counts_are_floor_or_ceil_of_n_w(raw: list[float], seed: int) -> None:
    weights = np.asarray(raw) / np.sum(raw)
    n = len(weights)
    counts = np.bincount(systematic_resample(weights, np.random.default_rng(seed)), minlength=n)
    expected = n * weights
    assert counts.sum() == n
    assert np.all(counts >= np.floor(expected - 1e-9)) and np.all(counts <= np.ceil(expected + 1e-9))


@settings(max_examples=10, deadline=None)
@given(st.lists(st.floats(0.01, 1.0), min_size=3, max_size=20), st.integers(0, 2**31 - 1))
def test_systematic_resampling_is_unbiased(raw: list[float], seed: int) -> None:
    weights = np.asarray(raw) / np.sum(raw)
    n = len(weights)
    rng = np.random.default_rng(seed)
    draws = 400
    mean = np.mean([np.bincount(systematic_resample(weights, rng), minlength=n) for _ in range(draws)], axis=0)
    # each count is floor or ceil of N·w, so its standard deviation is at most 1/2
    assert np.all(np.abs(mean - n * weights) < 4 * 0.5 / np.sqrt(draws))


def test_quaternion_average_matches_brute_force_minimiser() -> None:
    rng = np.random.default_rng(3)
    centre = Rotation.from_rotvec([0.3, -0.2, 1.0])
    spread = Rotation.from_rotvec(rng.normal(0, 0.3, (25, 3)))
    q = (spread * centre).as_quat()
    q[::2] *= -1  # signs must not matter
    w = rng.uniform(0.1, 1.0, 25)
    w /= w.sum()
    mats = Rotation.from_quat(q).as_matrix()

    def cost(rotvec: np.ndarray) -> float:
        R = Rotation.from_rotvec(rotvec).as_matrix()
        return float(np.sum(w * np.sum((mats - R) ** 2, axis=(1, 2))))

    best = minimize(cost, centre.as_rotvec(), method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-14})
    brute = Rotation.from_rotvec(best.x).as_quat()
    mean = quat.average(q, w)
    assert quat.angle_error_deg(mean[None], brute[None])[0] < 1e-3
    assert mean[3] >= 0


def test_quaternion_helpers_agree_with_scipy() -> None:
    rng = np.random.default_rng(4)
    rotvec = rng.normal(0, 1.0, (50, 3))
    rotvec[0] = 0.0
    rotvec[1] = [1e-9, 0.0, 0.0]
    q = quat.exp_rotvec(rotvec)
    np.testing.assert_allclose(quat.hemisphere(q), quat.hemisphere(Rotation.from_rotvec(rotvec).as_quat()),
                               atol=1e-12)
    back = quat.log_rotvec(q)
    np.testing.assert_allclose(Rotation.from_rotvec(back).as_matrix(), Rotation.from_rotvec(rotvec).as_matrix(),
                               atol=1e-10)
    np.testing.assert_allclose(quat.log_rotvec(-q), back, atol=1e-12)  # sign-invariant
    p = quat.exp_rotvec(rng.normal(0, 1.0, (50, 3)))
    product = quat.multiply(q, p)
    expected = (Rotation.from_quat(q) * Rotation.from_quat(p)).as_matrix()
    np.testing.assert_allclose(quat.to_matrix(product), expected, atol=1e-12)
    for R in Rotation.from_rotvec(rng.normal(0, 2.0, (20, 3))).as_matrix():
        np.testing.assert_allclose(quat.to_matrix(quat.from_matrix(R)), R, atol=1e-12)
    np.testing.assert_allclose(quat.angle_error_deg(q[:1], quat.multiply(quat.exp_rotvec(np.array([[0, 0, 0.1]])),
                                                                         q[:1])), [np.degrees(0.1)])


def test_quaternion_checks_name_the_array() -> None:
    with pytest.raises(FilterError, match="q_test.*zero"):
        quat.check_unit_quat_xyzw(np.zeros((2, 4)), "q_test")
    with pytest.raises(FilterError, match="q_test.*not unit"):
        quat.check_unit_quat_xyzw(np.array([[0.0, 0.0, 0.0, 2.0]]), "q_test")


def test_ess_resampling_keeps_weights_between_steps() -> None:
    stamps, T_true = vehicle_trajectory(120, rng=12)
    T_meas, _ = noisy_measurements(T_true, POS_STD_M, ROT_STD_RAD, rng=13)
    config = FilterConfig(**{**MATCHED, "resample": "ess"})
    pf = ParticleFilter(config, rng=14)
    pf.step(T_meas[0], int(stamps[0]))
    ess = []
    for stamp, T in zip(stamps[1:], T_meas[1:], strict=True):
        ess.append(pf.step(T, int(stamp)).ess)
        # after an update the weights are uniform exactly when the set was resampled (ESS < N/2)
        uniform = np.allclose(pf.weights, 1.0 / config.particles)
        assert uniform == (ess[-1] < 0.5 * config.particles)
    assert any(e >= 0.5 * config.particles for e in ess)  # some steps keep their weights
    assert any(e < 0.5 * config.particles for e in ess)
    out = filter_sequence(stamps, T_meas, config, rng=14)
    assert _median_position_error(out.T_world_cam, T_true) < 0.8 * _median_position_error(T_meas, T_true)
