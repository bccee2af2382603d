"""Scans of a moving recording moved to their images' times (calibration input), against the exact
poses of a synthetic drive; the notes the calibration file carries; bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fusionloc.dataset.recording import InputOptions, load_recording
from fusionloc.errors import InputError
from fusionloc.sim.synth_drive import write_drive_bag
from fusionloc.tools.calib_lidar_cam import main as calib_main


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory):
    path = tmp_path_factory.mktemp("motion") / "drive.bag"
    truth = write_drive_bag(path, scans=6, camera_hz=20.0, points=3000, image_offset_ns=37_000_000, rng=3)
    return path, truth


def _world_error_m(scan_points: np.ndarray, T_world_lidar: np.ndarray, truth_world: np.ndarray) -> np.ndarray:
    world = scan_points @ T_world_lidar[:3, :3].T + T_world_lidar[:3, 3]
    return np.linalg.norm(world - truth_world, axis=1)


def test_scans_move_to_their_images_times(drive) -> None:
    path, truth = drive
    moved = load_recording(path, InputOptions(move_to_images=True), progress=False)
    raw = load_recording(path, InputOptions(), progress=False)
    assert moved.notes["motion"].startswith("6 of 6 scans moved") and "per-point times" in moved.notes["motion"]
    assert raw.notes["motion"].startswith("not moved")
    image_ns = truth.image_stamps_ns
    for m, r in zip(moved.scans, raw.scans, strict=True):
        # each scan now carries its nearest image's stamp and sits in the LiDAR frame of that instant
        assert m.stamp_ns == image_ns[np.argmin(np.abs(image_ns - r.stamp_ns))] != r.stamp_ns
        T_world_lidar = truth.T_world_base(np.array([m.stamp_ns]))[0] @ truth.T_base_lidar
        assert np.max(_world_error_m(m.points_lidar, T_world_lidar, truth.points_world)) < 0.005
        # as recorded, the same scan read at the image's time is off by the motion over the gap and the sweep
        assert np.median(_world_error_m(r.points_lidar, T_world_lidar, truth.points_world)) > 0.05
        assert np.array_equal(m.rings, r.rings)
        assert r.intensity is not None and np.array_equal(m.intensity, r.intensity)  # the cloud's intensity field
        # each point keeps the ray it was measured on: its range from its sensor origin is unchanged
        assert r.origins_lidar is None and m.origins_lidar is not None
        np.testing.assert_allclose(np.linalg.norm(m.points_lidar - m.origins_lidar, axis=1),
                                   np.linalg.norm(r.points_lidar, axis=1), atol=1e-5)


def test_unknown_pose_topic_is_named(drive) -> None:
    path, _ = drive
    with pytest.raises(InputError, match="--pose-topic /nope: no such topic"):
        load_recording(path, InputOptions(move_to_images=True, pose_topic="/nope"), progress=False)


def test_motion_flags_need_targetless(drive, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = drive
    assert calib_main([str(path), "-o", str(tmp_path / "c.yaml"), "--pose-topic", "/odom"]) == 2
    assert "go with --targetless" in capsys.readouterr().err
    assert not (tmp_path / "c.yaml").exists()
