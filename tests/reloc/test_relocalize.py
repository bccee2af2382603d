"""`relocalize` and the streaming Relocalizer on a synthetic drive bag with a tiny trained run."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from train_fixtures import tiny_training_args

from fusionloc.calib.formats import read_calibration
from fusionloc.dataset.bagread import Bag
from fusionloc.dataset.layout import read_manifest
from fusionloc.dataset.stream import pair_frames, stream_frames
from fusionloc.dataset.tum import read_tum
from fusionloc.reloc.inference import load_run
from fusionloc.reloc.metrics import METRIC_KEYS
from fusionloc.reloc.particle_filter import FilterConfig
from fusionloc.reloc.relocalizer import Relocalizer
from fusionloc.sim.synth_drive import write_calibration_yaml, write_drive_bag
from fusionloc.tools.build_dataset import main as build_main
from fusionloc.tools.relocalize import main as reloc_main
from fusionloc.tools.train_reloc import main as train_main


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A drive bag, its calibration, the dataset built from it and an rgbd and an rgb run."""
    root = tmp_path_factory.mktemp("reloc")
    bag = root / "drive.bag"
    truth = write_drive_bag(bag, "ros1", scans=8, size=(160, 120), camera_hz=20.0, points=3000, sweep_s=0.0)
    calib = write_calibration_yaml(root / "calib.yaml", truth)
    data = root / "data"
    assert build_main([str(bag), "-o", str(data), "--split", "train", "--calib", str(calib), "--pose-topic", "/odom",
                       "--size", "80x64", "--workers", "1", "--no-progress"]) == 0
    out = {"bag": bag, "calib": calib, "data": data}
    for channels in ("rgbd", "rgb"):
        run = root / f"run_{channels}"
        assert train_main(tiny_training_args(data, run, channels, 8)) == 0
        out[channels] = run
    return out


def test_range_channel_equals_the_dataset(drive: dict[str, Path]) -> None:
    reloc = Relocalizer(drive["rgbd"], read_calibration(drive["calib"]), use_pf=False)
    assert reloc.settings.size_wh == (80, 64)
    manifest = read_manifest(drive["data"], "train")
    stamps_ds, _ = read_tum(drive["data"] / "train" / "poses.tum")
    by_stamp = dict(zip(stamps_ds.tolist(), manifest.rgb_paths, strict=True))
    compared = 0
    with Bag(drive["bag"]) as bag:
        scan_index, image_index, stamps = pair_frames(bag, "/velodyne_points", "/camera/image_raw", None)
        for frame, rgb, points in stream_frames(bag, "/velodyne_points", "/camera/image_raw", scan_index,
                                                image_index):
            rgb_stored, range_mm = reloc.network_input(rgb, points)
            rel = by_stamp[int(stamps[frame])]
            stored_range = cv2.imread(str(drive["data"] / rel.replace("/rgb/", "/range/")), cv2.IMREAD_UNCHANGED)
            stored_rgb = cv2.cvtColor(cv2.imread(str(drive["data"] / rel)), cv2.COLOR_BGR2RGB)
            np.testing.assert_array_equal(range_mm, stored_range)
            np.testing.assert_array_equal(rgb_stored, stored_rgb)
            compared += 1
    assert compared == len(manifest) and compared >= 6


def test_relocalize_with_ground_truth_topic(drive: dict[str, Path], tmp_path: Path) -> None:
    traj = tmp_path / "traj.tum"
    assert reloc_main([str(drive["bag"]), "--run", str(drive["rgbd"]), "--calib", str(drive["calib"]), "-o", str(traj),
                       "--gt", "/odom", "--particles", "200", "--no-progress"]) == 0
    stamps, T = read_tum(traj)
    stamps_ds, T_ds = read_tum(drive["data"] / "train" / "poses.tum")
    np.testing.assert_array_equal(np.sort(stamps), np.sort(stamps_ds))
    metrics = yaml.safe_load((tmp_path / "traj_eval" / "metrics.yaml").read_text())
    assert tuple(metrics["pf"]) == METRIC_KEYS and metrics["pf"]["frames"] == len(stamps)
    gt_stamps, T_gt = read_tum(tmp_path / "traj_eval" / "gt.tum")
    order = np.argsort(stamps_ds)
    np.testing.assert_allclose(T_gt[:, :3, 3], T_ds[order, :3, 3], atol=1e-5)  # the dataset's own ground truth
    # without the filter the output is the network's pose, the same as the evaluation's raw poses
    raw = tmp_path / "raw.tum"
    assert reloc_main([str(drive["bag"]), "--run", str(drive["rgbd"]), "--calib", str(drive["calib"]), "-o", str(raw),
                       "--no-pf", "--gt", str(tmp_path / "traj_eval" / "gt.tum"), "--no-progress"]) == 0
    _, T_raw = read_tum(raw)
    _, T_pred = read_tum(tmp_path / "traj_eval" / "pred.tum")
    np.testing.assert_allclose(T_raw[:, :3, 3], T_pred[:, :3, 3], atol=1e-5)
    assert not (tmp_path / "raw_eval" / "pf.tum").exists()
    # --test-crops reaches the network's queries: the poses of the Predictor on the dataset's frames
    crops = tmp_path / "crops.tum"
    assert reloc_main([str(drive["bag"]), "--run", str(drive["rgbd"]), "--calib", str(drive["calib"]), "-o",
                       str(crops), "--no-pf", "--test-crops", "3", "--gt", "/odom", "--no-progress"]) == 0
    assert yaml.safe_load((tmp_path / "crops_eval" / "metrics.yaml").read_text())["source"]["test_crops"] == 3
    stamps_crops, T_crops = read_tum(crops)
    T_split = load_run(drive["rgbd"], crops=3).predict_split(drive["data"], "train")
    np.testing.assert_allclose(T_crops[np.argsort(stamps_crops)][:, :3, 3], T_split[order, :3, 3], atol=1e-4)
    assert reloc_main([str(drive["bag"]), "--run", str(drive["rgbd"]), "--calib", str(drive["calib"]),
                       "-o", str(traj)]) == 1  # exists
    # --filter-from takes every filter setting of an earlier evaluation, over the flags' defaults
    again = tmp_path / "again.tum"
    assert reloc_main([str(drive["bag"]), "--run", str(drive["rgbd"]), "--calib", str(drive["calib"]), "-o",
                       str(again), "--gt", "/odom", "--filter-from", str(tmp_path / "traj_eval" / "metrics.yaml"),
                       "--no-progress"]) == 0
    used = yaml.safe_load((tmp_path / "again_eval" / "metrics.yaml").read_text())["filter"]["config"]
    assert used == metrics["filter"]["config"] and used["particles"] == 200
    np.testing.assert_array_equal(read_tum(again)[1], T)  # same settings and seed: the same trajectory


def test_relocalize_writes_the_odometry_consensus(drive: dict[str, Path], tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str],
                                                  caplog: pytest.LogCaptureFixture) -> None:
    traj = tmp_path / "cons.tum"
    assert reloc_main([str(drive["bag"]), "--run", str(drive["rgbd"]), "--calib", str(drive["calib"]), "-o", str(traj),
                       "--gt", "/odom", "--particles", "200", "--odometry", "--consensus", "--no-progress"]) == 0
    assert "--consensus: poses within 0.2 m" in caplog.text  # the default sigma: a warning
    metrics = yaml.safe_load((tmp_path / "cons_eval" / "metrics.yaml").read_text())
    assert metrics["source"]["consensus"] is True and metrics["cons"]["frames"] == metrics["raw"]["frames"]
    assert metrics["consensus"]["radius_m"] == pytest.approx(2.0 * metrics["filter"]["config"]["sigma"])
    # the trajectory is the consensus, the evaluation also holds the filter's
    np.testing.assert_allclose(read_tum(traj)[1], read_tum(tmp_path / "cons_eval" / "cons.tum")[1], atol=1e-6)
    assert (tmp_path / "cons_eval" / "pf.tum").is_file()
    offline = tmp_path / "offline.tum"
    assert reloc_main([str(drive["bag"]), "--run", str(drive["rgbd"]), "--calib", str(drive["calib"]), "-o",
                       str(offline), "--particles", "200", "--odometry", "--consensus", "--offline",
                       "--no-progress"]) == 0
    assert "offline odometry consensus" in offline.read_text().splitlines()[0]
    assert read_tum(offline)[1].shape == read_tum(traj)[1].shape
    assert reloc_main([str(drive["bag"]), "--run", str(drive["rgbd"]), "--calib", str(drive["calib"]),
                       "-o", str(tmp_path / "no.tum"), "--odometry", "--offline"]) == 2
    assert "--offline is a setting of --consensus" in capsys.readouterr().err
    for extra in ([], ["--map", str(tmp_path)]):
        assert reloc_main([str(drive["bag"]), "--run", str(drive["rgbd"]), "--calib", str(drive["calib"]),
                           "-o", str(tmp_path / "no.tum"), "--consensus", *(["--odometry"] if extra else []),
                           *extra]) == 2
        assert "--consensus needs --odometry" in capsys.readouterr().err
    assert not (tmp_path / "no.tum").exists()


def test_streaming_api_and_bad_frames(drive: dict[str, Path]) -> None:
    calib = read_calibration(drive["calib"])
    reloc = Relocalizer(drive["rgbd"], calib, FilterConfig(particles=50), rng=1)
    assert reloc.predictor.crops == 1 and Relocalizer(drive["rgbd"], calib, crops=5).predictor.crops == 5
    rgb = np.zeros((120, 160, 3), np.uint8)
    points = np.array([[5.0, 0.0, 0.0], [6.0, 1.0, 0.5]])
    T, cov = reloc.step(rgb, points, 1_000)
    assert T.shape == (4, 4) and cov is not None and cov.shape == (6, 6)
    assert reloc.last is not None and reloc.last.events == ("init",)
    with pytest.raises(Exception, match="scan_points_lidar"):
        reloc.step(rgb, None, 2_000)
    with pytest.raises(Exception, match="160x120"):
        reloc.step(np.zeros((60, 80, 3), np.uint8), points, 3_000)
    rgb_only = Relocalizer(drive["rgb"], calib, use_pf=False)
    T_rgb, cov_rgb = rgb_only.step(rgb, None, 1_000)
    assert T_rgb.shape == (4, 4) and cov_rgb is None


def test_rgbd_run_on_a_bag_without_lidar(drive: dict[str, Path], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    from fusionloc.dataset.bagwrite import BagWriter

    bag = tmp_path / "camera_only.bag"
    calib = read_calibration(drive["calib"])
    with BagWriter(bag, "ros1") as writer:
        for k in range(3):
            writer.add_image("/camera/image_raw", 10**9 + k * 10**8, "camera_optical",
                             np.zeros((120, 160, 3), np.uint8), "rgb8")
    assert calib.camera.size == (160, 120)
    rc = reloc_main([str(bag), "--run", str(drive["rgbd"]), "--calib", str(drive["calib"]), "-o",
                     str(tmp_path / "t.tum")])
    assert rc == 1
    assert "uses rgbd input but the bag has no PointCloud2 topic" in capsys.readouterr().err
    # an rgb run relocalizes the same bag from images alone
    assert reloc_main([str(bag), "--run", str(drive["rgb"]), "--calib", str(drive["calib"]), "-o",
                       str(tmp_path / "t.tum"), "--no-progress"]) == 0
    assert len(read_tum(tmp_path / "t.tum")[0]) == 3


def test_missing_inputs_are_one_line_errors(drive: dict[str, Path], tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "t.tum")
    assert reloc_main([str(tmp_path / "nope.bag"), "--run", str(drive["rgbd"]), "--calib", str(drive["calib"]),
                       "-o", out]) == 1
    assert "nope.bag" in capsys.readouterr().err
    assert reloc_main([str(drive["bag"]), "--run", str(tmp_path / "norun"), "--calib", str(drive["calib"]),
                       "-o", out]) == 1
    assert "norun" in capsys.readouterr().err
    assert reloc_main([str(drive["bag"]), "--run", str(drive["rgbd"]), "--calib", str(tmp_path / "c.yaml"),
                       "-o", out]) == 1
    assert "c.yaml" in capsys.readouterr().err
    assert reloc_main([str(drive["bag"]), "--run", str(drive["rgbd"]), "--calib", str(drive["calib"]),
                       "--lidar-topic", "/nope", "-o", out]) == 1
    assert "/nope" in capsys.readouterr().err
    no_filter = tmp_path / "metrics.yaml"
    no_filter.write_text("raw: {frames: 3}\n")
    assert reloc_main([str(drive["bag"]), "--run", str(drive["rgbd"]), "--calib", str(drive["calib"]),
                       "--filter-from", str(no_filter), "-o", out]) == 1
    err = capsys.readouterr().err
    assert "metrics.yaml: no 'filter: config:' section" in err and len(err.strip().splitlines()) == 1
    assert not Path(out).exists()


def test_intrinsics_come_from_the_recording_like_build_dataset(drive: dict[str, Path], tmp_path: Path) -> None:
    """A calibration made at another resolution still relocalizes the bag: the CameraInfo topic wins."""
    import dataclasses

    from fusionloc.calib.formats import write_calibration

    calib = read_calibration(drive["calib"])
    other = tmp_path / "calib_2x.yaml"
    write_calibration(other, dataclasses.replace(calib, camera=calib.camera.scaled(2 * calib.camera.width,
                                                                                  2 * calib.camera.height)))
    poses = {}
    for name, path in (("same", drive["calib"]), ("2x", other)):
        out = tmp_path / f"{name}.tum"
        assert reloc_main([str(drive["bag"]), "--run", str(drive["rgbd"]), "--calib", str(path), "-o", str(out),
                           "--no-pf", "--no-progress"]) == 0
        poses[name] = read_tum(out)[1]
    np.testing.assert_array_equal(poses["same"], poses["2x"])


def test_stored_frames_travel_in_the_checkpoint(drive: dict[str, Path], tmp_path: Path,
                                                caplog: pytest.LogCaptureFixture) -> None:
    import shutil

    from fusionloc.reloc.inference import load_run
    from fusionloc.reloc.relocalizer import render_settings

    moved = tmp_path / "run_moved"
    shutil.copytree(drive["rgbd"], moved)
    config = yaml.safe_load((moved / "config.yaml").read_text())
    config["dataset"] = str(tmp_path / "dataset-not-here")
    (moved / "config.yaml").write_text(yaml.safe_dump(config))
    predictor = load_run(moved)
    assert predictor.stored_frames == {"size_wh": [80, 64], "range_mode": "euclidean"}
    settings = render_settings(moved, predictor)
    assert settings.size_wh == (80, 64) and "stored frames" in settings.source
    # a run saved without them falls back to its dataset.yaml, then (dataset gone) to the input size
    predictor.stored_frames = None
    assert render_settings(drive["rgbd"], predictor).source.endswith("dataset.yaml")
    with caplog.at_level("WARNING"):
        assert render_settings(moved, predictor).source == "network input size"
    assert "training dataset not found" in caplog.text


def test_gated_relocalize_needs_enough_training_frames(drive: dict[str, Path], tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    # the drive's 8 training frames are too few for the 15 colour statistics of the appearance model
    traj = tmp_path / "gated.tum"
    assert reloc_main([str(drive["bag"]), "--run", str(drive["rgbd"]), "--calib", str(drive["calib"]), "-o", str(traj),
                       "--gated", "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "more frames than its 15 statistics" in err[0] and str(drive["data"] / "train") in err[0]
    assert not traj.exists()
