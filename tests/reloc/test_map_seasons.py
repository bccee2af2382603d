"""The map stage on the simulated campus: build-map of a summer train drive, used in autumn (test1)
with a CNN stand-in tens of metres off; the command-line errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from fusionloc.calib.transforms import from_rotvec
from fusionloc.dataset.tum import read_tum
from fusionloc.reloc.evaluate import map_filter_sequence
from fusionloc.reloc.icp import IcpRefiner
from fusionloc.reloc.lidar_map import read_map
from fusionloc.reloc.map_likelihood import MapConfig, MapModel
from fusionloc.reloc.metrics import pose_errors
from fusionloc.reloc.particle_filter import FilterConfig
from fusionloc.reloc.split_eval import split_camera_scans
from fusionloc.tools.build_dataset import main as build_main
from fusionloc.tools.build_map import main as map_main
from fusionloc.tools.eval_reloc import main as eval_main
from fusionloc.tools.relocalize import main as reloc_main
from fusionloc.tools.sim_rig import main as sim_main


@pytest.fixture(scope="module")
def campus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A summer train drive and an autumn test1 drive of the same campus along the first 30 scans of the
    same route (trajectory seed 1, so that a short train drive covers it whole; the same seed also draws
    the same range noise on static surfaces, while foliage, grass and pedestrians differ), their dataset
    and the map of the train drive."""
    root = tmp_path_factory.mktemp("seasons")
    for split, condition, seed, frames in (("train", "train", 1, 90), ("test1", "test1", 1, 30)):
        assert sim_main(["drive", str(root / split), "--condition", condition, "--frames", str(frames), "--seed",
                         str(seed), "--world-seed", "7", "--resolution", "96x54", "--camera-hz", "10"]) == 0
        assert build_main([str(root / split / "recording.bag"), "-o", str(root / "data"), "--split", split,
                           "--calib", str(root / "train" / "truth.yaml"), "--pose-topic", "/odom", "--size", "48x27",
                           "--workers", "0", "--no-progress"]) == 0
    assert map_main([str(root / "data"), "--split", "train", "-o", str(root / "map"), "--no-progress"]) == 0
    return {"root": root, "data": root / "data", "map": root / "map"}


def test_build_map_writes_a_map_of_the_train_split(campus: dict[str, Path]) -> None:
    info = yaml.safe_load((campus["map"] / "map.yaml").read_text())
    assert info["frame"] == "map" and info["split"] == "train" and info["voxel_m"] == 0.1
    assert info["frames"] == 90 and info["deskewed_scans"] == 90
    assert [Path(p).name for p in info["source_bags"]] == ["recording.bag"]
    lidar_map = read_map(campus["map"])
    assert len(lidar_map) == info["points"] > 10_000
    # ground-truth poses put the ground of the avenue at z ~ 0 in the map
    assert abs(np.median(lidar_map.points_world[:, 2][lidar_map.points_world[:, 2] < 0.5])) < 0.1


def test_summer_map_localizes_autumn_with_a_cnn_tens_of_metres_off(campus: dict[str, Path]) -> None:
    stamps, T_gt = read_tum(campus["data"] / "test1" / "poses.tum")
    rng = np.random.default_rng(0)
    T_cnn = T_gt.copy()
    T_cnn[:, :3, 3] += [20.0, 1.0, 0.2] + rng.normal(0, [3.0, 0.5, 0.1], (len(T_gt), 3))
    for i in range(len(T_cnn)):
        T_cnn[i, :3, :3] = from_rotvec(rng.normal(0, np.radians(0.2), 3))[:3, :3] @ T_cnn[i, :3, :3]
    lidar_map = read_map(campus["map"])
    model = MapModel(lidar_map.points_world, MapConfig(seed_position_std_m=(25.0, 1.5, 0.3)), campus["map"])
    run = map_filter_sequence(stamps, T_cnn, split_camera_scans(campus["data"], "test1"),
                              FilterConfig(sigma_position_m=15.0, sigma_orientation=0.01, gate_position_m=85.0), model,
                              IcpRefiner(lidar_map.points_world, lidar_map.normals_world), rng=1)
    raw, _ = pose_errors(T_cnn, T_gt, "cnn", "gt")
    trans, rot = pose_errors(run.T_world_cam_icp[20:], T_gt[20:], "icp", "gt")
    assert np.median(raw) > 15.0
    assert np.median(trans) <= 0.10 and np.percentile(trans, 95) <= 0.3, trans
    assert np.median(rot) <= 0.2, rot


def test_map_command_errors(campus: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "o")
    assert map_main([str(campus["data"]), "--split", "nope", "-o", out]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "splits.nope.bags" in err
    assert map_main([str(campus["data"]), "-o", str(campus["map"])]) == 1
    assert "output exists" in capsys.readouterr().err
    pred = campus["data"] / "test1" / "poses.tum"
    assert eval_main(["--pred", str(pred), "--gt", str(pred), "--map", str(campus["map"]), "-o", out]) == 2
    assert "--map needs the scans" in capsys.readouterr().err
    assert reloc_main([str(campus["root"] / "test1" / "recording.bag"), "--run", "run", "--calib", "c.yaml",
                       "--map", str(campus["map"]), "--no-pf", "-o", str(tmp_path / "t.tum")]) == 2
    assert "--map needs the particle filter" in capsys.readouterr().err


def test_map_stage_without_matched_settings_warns(campus: dict[str, Path], caplog: pytest.LogCaptureFixture) -> None:
    from fusionloc.reloc.track import map_stage

    lidar_map = read_map(campus["map"])
    matched = MapConfig(seed_position_std_m=(25.0, 1.5, 0.3))
    with caplog.at_level("WARNING"):
        model, _ = map_stage(lidar_map, matched, "--sigma-from SPLIT")
    assert model.config == matched and not caplog.records
    with caplog.at_level("WARNING"):
        model, _ = map_stage(lidar_map, None, "--sigma-from SPLIT")
    assert model.config == MapConfig()
    assert any("without --sigma-from SPLIT" in r.getMessage() for r in caplog.records)


def test_route_candidates_find_the_robot_however_far_off_the_cnn(campus: dict[str, Path]) -> None:
    """A CNN 25 m off with a seed spread of 2 m: only the candidates drawn along the map's route reach
    the true pose, and a CNN pose beyond the gate does not drag the particles away from the fit."""
    stamps, T_gt = read_tum(campus["data"] / "test1" / "poses.tum")
    rng = np.random.default_rng(5)
    T_cnn = T_gt.copy()
    T_cnn[:, :3, 3] += [25.0, 0.5, 0.0] + rng.normal(0, [1.0, 0.3, 0.05], (len(T_gt), 3))
    lidar_map = read_map(campus["map"])
    assert lidar_map.route is not None and len(lidar_map.route) == 90
    config = FilterConfig(sigma_position_m=2.0, sigma_orientation=0.01, init_position_m=2.0)
    icp = IcpRefiner(lidar_map.points_world, lidar_map.normals_world)
    errors = {}
    for name, route in (("route", lidar_map.route), ("none", None)):
        model = MapModel(lidar_map.points_world, MapConfig(), campus["map"], route)
        run = map_filter_sequence(stamps, T_cnn, split_camera_scans(campus["data"], "test1"), config, model, icp, rng=2)
        errors[name] = pose_errors(run.T_world_cam_icp[10:], T_gt[10:], "icp", "gt")[0]
    assert np.median(errors["route"]) <= 0.10 and np.percentile(errors["route"], 95) <= 0.3, errors["route"]
    assert np.median(errors["none"]) > 5.0  # drawn around the CNN alone, no candidate reaches the robot
