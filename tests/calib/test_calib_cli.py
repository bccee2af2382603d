import numpy as np
import pytest
import yaml

from fusionloc.calib.fine import FineConfig
from fusionloc.calib.pipeline import CalibConfig, calibrate
from fusionloc.calib.transforms import perturb, transform_error
from fusionloc.dataset.recording import InputOptions, load_recording
from fusionloc.errors import CalibrationError
from fusionloc.sim.record import SweepConfig, record_calib_sweep
from fusionloc.tools.calib_lidar_cam import main


@pytest.fixture(scope="module")
def sweep_bag(tmp_path_factory):
    out = tmp_path_factory.mktemp("calib") / "sweep"
    record_calib_sweep(out, SweepConfig(poses=5, resolution=(640, 360), camera_hz=10.0, hold_scans=3,
                                        extrinsic_seed=4))
    truth = yaml.safe_load((out / "truth.yaml").read_text())
    return out / "recording.bag", np.array(truth["T_cam_lidar"])


def test_cli_calibrates_a_sweep(sweep_bag, tmp_path):
    bag, truth = sweep_bag
    out = tmp_path / "calib.yaml"
    rc = main([str(bag), "-o", str(out), "--export", "kitti", "--export", "ros-tf", "--overlay",
               str(tmp_path / "overlay"), "--no-progress"])
    assert rc == 0
    data = yaml.safe_load(out.read_text())
    rot_deg, trans_m = transform_error(np.array(data["T_cam_lidar"]), truth)
    assert rot_deg < 1.5 and trans_m < 0.05
    assert data["mode"] == "target" and len(data["frame_scores"]) >= 3
    assert set(data["uncertainty"]) == {"rot_x_deg", "rot_y_deg", "rot_z_deg", "trans_x_cm", "trans_y_cm",
                                        "trans_z_cm"}
    assert data["search_box"] == {"half_width_deg": 0.5, "half_width_cm": 2.0, "around": "coarse stage"}
    assert data["observability"]["usable_frames"] == len(data["frame_scores"])
    assert isinstance(data["poorly_observed_axes"], list) and isinstance(data["axes_at_search_bound"], list)
    assert data["edge_points"]["depth_steps"] > 0 and data["edge_points"]["intensity_steps"] > 0
    assert (tmp_path / "calib.kitti_velo_to_cam.txt").is_file() and (tmp_path / "calib.ros_static_tf.txt").is_file()
    assert sorted(p.name for p in (tmp_path / "overlay").iterdir())[0].startswith("frame00_")
    assert main([str(bag), "-o", str(out), "--no-progress"]) == 1  # exists without --overwrite


def test_cli_board_outline_and_depth_steps_only_are_recorded_in_the_yaml(sweep_bag, tmp_path):
    bag, truth = sweep_bag
    out = tmp_path / "calib.yaml"
    assert main([str(bag), "-o", str(out), "--board-outline", "--no-intensity-edges", "--overlay",
                 str(tmp_path / "overlay"), "--no-progress"]) == 0
    data = yaml.safe_load(out.read_text())
    assert data["config"]["board_model_edges"] is True
    assert data["config"]["intensity_edge_weight"] == 0.0 and data["edge_points"]["intensity_steps"] == 0
    rot_deg, trans_m = transform_error(np.array(data["T_cam_lidar"]), truth)
    assert rot_deg < 1.5 and trans_m < 0.05


def test_cli_wrong_topic_lists_those_present(sweep_bag, tmp_path, capsys):
    bag, _ = sweep_bag
    out = tmp_path / "calib.yaml"
    assert main([str(bag), "-o", str(out), "--lidar-topic", "/nope", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "/nope not found" in err and "/velodyne_points" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_cli_intrinsics_errors(sweep_bag, tmp_path, capsys):
    bag, _ = sweep_bag
    out = tmp_path / "calib.yaml"
    assert main([str(bag), "-o", str(out), "--camera-info", str(tmp_path / "missing.yaml"), "--no-progress"]) == 1
    assert "missing.yaml" in capsys.readouterr().err
    small = tmp_path / "small.yaml"
    small.write_text(yaml.safe_dump({"image_width": 320, "image_height": 180, "distortion_model": "plumb_bob",
                                     "camera_matrix": {"data": [300, 0, 160, 0, 300, 90, 0, 0, 1]},
                                     "distortion_coefficients": {"data": [0, 0, 0, 0, 0]}}))
    assert main([str(bag), "-o", str(out), "--camera-info", str(small), "--no-progress"]) == 1
    assert "640x360 but the intrinsics are for 320x180" in capsys.readouterr().err
    assert main([str(bag), "-o", str(out), "--targetless", "--no-progress"]) == 1
    assert "--init" in capsys.readouterr().err
    assert not out.exists()


def test_no_board_found_names_the_poses(sweep_factory):
    sweep = sweep_factory(3, extrinsic_seed=5, board=False, scans_per_pose=3)
    with pytest.raises(CalibrationError, match=r"no board found in any of \d+ still poses \(pose 0 \(scans"):
        calibrate(sweep.recording, CalibConfig(workers=1), progress=False)


def test_kitti_targetless_refinement(kitti_dir):
    recording = load_recording(kitti_dir, InputOptions(kitti_frames=(1, 2)), progress=False)
    reflectance = np.fromfile(kitti_dir / "velodyne" / "000001.bin", dtype=np.float32).reshape(-1, 4)[:, 3]
    np.testing.assert_array_equal(recording.scans[0].intensity, reflectance)
    T_kitti = recording.T_cam_lidar_init
    start = perturb(T_kitti, np.radians([0.3, -0.25, 0.2]), [0.02, -0.01, 0.015])
    config = CalibConfig(fine=FineConfig(search_deg=1.0, search_cm=5.0))
    run = calibrate(recording, config, targetless=True, T_init=start, progress=False)
    rot_deg, trans_m = transform_error(run.T_cam_lidar, T_kitti)
    assert rot_deg < 0.25 < transform_error(start, T_kitti)[0]
    assert trans_m < 0.1
    assert run.fine.score > run.fine.start_score


def test_cli_refuses_one_kitti_frame_in_one_line(kitti_dir, tmp_path, capsys):
    out = tmp_path / "calib.yaml"
    rc = main([str(kitti_dir), "-o", str(out), "--targetless", "--kitti-frames", "1:1", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and not out.exists()
    assert "1 of 1 frames have >= 100 LiDAR edge points in view" in err and "refusing to refine" in err


def test_cli_restarts_reach_the_fine_config(tmp_path, capsys):
    from fusionloc.tools.calib_lidar_cam import _config, build_parser

    args = build_parser().parse_args(["in", "-o", str(tmp_path / "c.yaml"), "--targetless", "--restarts", "0"])
    assert _config(args).fine.restarts == 0 and _config(args).fine.near_restarts == 0
    with pytest.raises(SystemExit) as usage:
        main(["in", "-o", str(tmp_path / "c.yaml"), "--restarts", "-1"])
    assert usage.value.code == 2 and "--restarts: expected an integer >= 0" in capsys.readouterr().err
