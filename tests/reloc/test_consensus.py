"""The odometry consensus of CNN poses: synthetic drives with known poses, runs of wrong poses, chain breaks."""

import numpy as np
import pytest

from fusionloc.errors import FilterError, InputError
from fusionloc.reloc import quaternion as quat
from fusionloc.reloc.consensus import ConsensusConfig, OdometryConsensus, consensus_sequence
from fusionloc.reloc.evaluate import evaluate_sequence, odometry_filter
from fusionloc.reloc.map_synthetic import STEP_NS, relative_motions, u_turn_drive
from fusionloc.reloc.particle_filter import FilterConfig


def cnn_with_a_look_alike(T_true: np.ndarray, rng: np.random.Generator, start: int, frames: int) -> np.ndarray:
    """A CNN stand-in: 1 m noise, and ``frames`` frames in a row from ``start`` 30 m off along the road
    (a look-alike place, consistent from frame to frame)."""
    T = T_true.copy()
    T[:, :3, 3] += rng.normal(0.0, 1.0, (len(T), 3)) * [1, 1, 0.1]
    T[start:start + frames, :3, 3] += [30.0, 0.0, 0.0]
    return T


def test_consensus_outvotes_a_run_of_wrong_poses_through_a_u_turn() -> None:
    """A 12-frame run 30 m off inside a 4 s window of 40 frames: the consensus stays on the road."""
    rng = np.random.default_rng(3)
    T_true = u_turn_drive(240)
    T_cnn = cnn_with_a_look_alike(T_true, rng, 100, 12)
    motions = relative_motions(T_true)
    motions[1:, :3, 3] *= 1.0 + rng.normal(0.0, 0.02, (len(T_true) - 1, 1))  # 2 % scale noise
    stamps = np.arange(len(T_true), dtype=np.int64) * STEP_NS
    out = consensus_sequence(stamps, T_cnn, motions, 3.0, ConsensusConfig(window_s=4.0))
    error = np.linalg.norm(out.T_world_cam[:, :3, 3] - T_true[:, :3, 3], axis=1)
    raw = np.linalg.norm(T_cnn[:, :3, 3] - T_true[:, :3, 3], axis=1)
    assert raw[100:112].min() > 25.0
    assert error[100:112].max() < 2.0  # the run is outvoted
    assert np.median(error[40:]) < 0.5 * np.median(raw[40:])  # and the window averages the noise
    assert out.support[39] >= 30 and out.support[105] <= 34  # the 6 wrong poses so far are not in the set


def test_consensus_follows_the_poses_when_they_all_agree() -> None:
    """Exact poses and motions: every frame's estimate is the truth, supported by the whole window."""
    T_true = u_turn_drive(60)
    stamps = np.arange(60, dtype=np.int64) * STEP_NS
    out = consensus_sequence(stamps, T_true, relative_motions(T_true), 1.0, ConsensusConfig(window_s=2.0))
    np.testing.assert_allclose(out.T_world_cam, T_true, atol=1e-9)
    assert list(out.support[:3]) == [1, 2, 3] and out.support[-1] == 20  # 2 s at 10 Hz


def test_a_refused_registration_starts_the_window_again() -> None:
    """After a NaN motion the earlier poses cannot be carried: the estimate is the new frame's own pose."""
    T_true = u_turn_drive(30)
    T_cnn = T_true.copy()
    T_cnn[20:, :3, 3] += [5.0, 0.0, 0.0]  # after the break the CNN is 5 m off, so the old poses would outvote it
    motions = relative_motions(T_true)
    motions[20] = np.nan
    out = consensus_sequence(np.arange(30, dtype=np.int64) * STEP_NS, T_cnn, motions, 1.0)
    np.testing.assert_allclose(out.T_world_cam[20], T_cnn[20], atol=1e-9)
    assert out.support[20] == 1 and out.support[29] == 10


def test_consensus_waits_for_a_measurement_and_skips_missing_ones() -> None:
    cons = OdometryConsensus(2.0)
    estimate, support = cons.step(None, 0)
    assert np.all(np.isnan(estimate)) and support == 0
    estimate, support = cons.step(np.eye(4), 1, np.eye(4))
    np.testing.assert_allclose(estimate, np.eye(4))
    assert support == 1
    _, support = cons.step(np.full((4, 4), np.nan), 2, np.eye(4))
    assert support == 1


def test_evaluation_with_odometry_reports_the_consensus() -> None:
    rng = np.random.default_rng(4)
    T_true = u_turn_drive(120)
    T_cnn = cnn_with_a_look_alike(T_true, rng, 50, 10)
    stamps = np.arange(120, dtype=np.int64) * STEP_NS
    config = FilterConfig(particles=200, sigma_position_m=1.5, sigma_orientation=0.02, gate_position_m=8.0)
    ev = odometry_filter(evaluate_sequence(stamps, T_cnn, T_true, config, rng=0), relative_motions(T_true), config, 0,
                         ConsensusConfig(window_s=4.0))
    assert ev.consensus is not None and ev.consensus.radius_m == pytest.approx(3.0)
    assert ev.offline_consensus is not None and ev.offline_consensus.config.future_s == 24.0
    metrics = ev.metrics()
    assert metrics["cons"]["frames"] == metrics["offline"]["frames"] == 120
    assert metrics["cons"]["translation_p95_m"] < 0.2 * metrics["raw"]["translation_p95_m"]
    assert metrics["offline"]["translation_p95_m"] < 0.2 * metrics["raw"]["translation_p95_m"]


def test_orientation_and_height_come_from_the_nearest_pose_in_time_even_when_its_position_is_off() -> None:
    """The odometry drifts 0.3° in pitch per frame, so a pose carried over frames tilts. Frames 30-39 have
    the right orientation and height but are 30 m off along the road: their own orientation and height
    are taken (not those of frame 29 carried over up to 10 frames), and their position is outvoted."""
    rng = np.random.default_rng(7)
    T_true = u_turn_drive(60)
    T_cnn = cnn_with_a_look_alike(T_true, rng, 30, 10)
    T_cnn[:, 2, 3] = T_true[:, 2, 3]
    motions = relative_motions(T_true)
    tilt = quat.to_matrix(quat.exp_rotvec(np.array([[np.radians(0.3), 0.0, 0.0]])))[0]  # about the camera's x axis
    motions[1:, :3, :3] = motions[1:, :3, :3] @ tilt
    stamps = np.arange(60, dtype=np.int64) * STEP_NS
    out = consensus_sequence(stamps, T_cnn, motions, 3.0, ConsensusConfig(window_s=4.0))
    np.testing.assert_allclose(out.T_world_cam[30:40, :3, :3], T_true[30:40, :3, :3], atol=1e-9)
    np.testing.assert_allclose(out.T_world_cam[30:40, 2, 3], T_true[30:40, 2, 3], atol=1e-9)
    assert np.linalg.norm(out.T_world_cam[30:40, :2, 3] - T_true[30:40, :2, 3], axis=1).max() < 3.0
    assert out.support[35] == 30  # 36 poses so far, the 6 of the run not in the set that gives the position


def test_offline_consensus_outvotes_a_wrong_start_that_the_causal_one_follows() -> None:
    """The first 15 frames 30 m off: the causal window holds only them there, the offline one also the
    good poses after them."""
    rng = np.random.default_rng(5)
    T_true = u_turn_drive(120)
    T_cnn = cnn_with_a_look_alike(T_true, rng, 0, 15)
    motions = relative_motions(T_true)
    motions[1:, :3, 3] *= 1.0 + rng.normal(0.0, 0.02, (len(T_true) - 1, 1))
    stamps = np.arange(120, dtype=np.int64) * STEP_NS
    causal = consensus_sequence(stamps, T_cnn, motions, 3.0, ConsensusConfig(window_s=4.0))
    offline = consensus_sequence(stamps, T_cnn, motions, 3.0, ConsensusConfig.offline(4.0))
    error = {name: np.linalg.norm(out.T_world_cam[:, :3, 3] - T_true[:, :3, 3], axis=1)
             for name, out in (("causal", causal), ("offline", offline))}
    assert error["causal"][:15].min() > 25.0
    assert error["offline"][:15].max() < 2.0
    assert offline.support[60] == 80  # 4 s before and 4 s after at 10 Hz
    assert np.median(error["offline"][40:80]) <= np.median(error["causal"][40:80])


def test_offline_consensus_without_a_future_is_the_causal_one() -> None:
    """The batch code path with a window that ends at the frame gives the streaming estimates."""
    rng = np.random.default_rng(6)
    T_true = u_turn_drive(80)
    T_cnn = cnn_with_a_look_alike(T_true, rng, 30, 8)
    motions = relative_motions(T_true)
    motions[50] = np.nan
    stamps = np.arange(80, dtype=np.int64) * STEP_NS
    causal = consensus_sequence(stamps, T_cnn, motions, 3.0, ConsensusConfig(window_s=3.0))
    batch = consensus_sequence(stamps, T_cnn, motions, 3.0, ConsensusConfig(window_s=3.0, future_s=1e-12))
    np.testing.assert_allclose(batch.T_world_cam, causal.T_world_cam, atol=1e-9)
    np.testing.assert_array_equal(batch.support, causal.support)


@pytest.mark.parametrize("kwargs", [{"window_s": 0.0}, {"radius_sigmas": -1.0}, {"gate_orientation_deg": float("nan")},
                                    {"future_s": -1.0}])
def test_bad_consensus_settings_are_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(FilterError, match="consensus"):
        ConsensusConfig(**kwargs)


def test_bad_consensus_input_is_refused() -> None:
    with pytest.raises(FilterError, match="radius_m"):
        OdometryConsensus(0.0)
    cons = OdometryConsensus(1.0)
    cons.step(np.eye(4), 10)
    with pytest.raises(FilterError, match="stamps must increase"):
        cons.step(np.eye(4), 10, np.eye(4))
    with pytest.raises(InputError, match="motions"):
        consensus_sequence(np.arange(3), np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (2, 1, 1)), 1.0)
    with pytest.raises(FilterError, match="stamps_ns"):
        consensus_sequence(np.arange(2), np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (3, 1, 1)), 1.0)
