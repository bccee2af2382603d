"""The whole chain on tiny sizes: sweep -> calibration -> drives -> dataset -> training -> Table 2 -> relocalize,
then one learning-curve point on its dataset."""

import re
import subprocess
import sys

import numpy as np
import pytest
import yaml

from fusionloc.calib.formats import read_calibration
from fusionloc.calib.transforms import transform_error
from fusionloc.dataset.layout import read_manifest
from fusionloc.dataset.tum import read_tum


def test_tiny_demo_runs_the_whole_pipeline(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "fusionloc.tools.demo", "--out", str(out), "--preset", "tiny"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]

    rot_deg, trans_m = transform_error(read_calibration(out / "calib.yaml").T_cam_lidar,
                                       read_calibration(out / "sweep" / "truth.yaml").T_cam_lidar)
    assert rot_deg < 0.5 and trans_m < 0.03

    for split in ("train", "test1", "test2"):
        assert len(read_manifest(out / "dataset", split)) > 5
    table2 = (out / "table2" / "table2.md").read_text()
    for row in ("PoseNet", "PoseNet+Depth", "PoseNet+PF", "Proposed", "Proposed, range only", "PoseNet+PF + odometry",
                "Proposed + odometry", "Proposed, range only + odometry", "PoseNet + consensus",
                "PoseNet+Depth + consensus", "PoseNet+Depth, range only + consensus", "Proposed, gated",
                "Proposed, gated + odometry", "PoseNet+Depth, gated + consensus",
                "PoseNet+Depth, range only + offline consensus", "PoseNet+Depth, gated + offline consensus",
                "Retrieval (nearest training image)", "Proposed + map", "+ ICP"):
        assert re.search(rf"^\| {re.escape(row)} \|", table2, re.MULTILINE), table2
    assert "predicts with LiDAR odometry" in table2
    # the odometry registered the test drive's scans: its filter ran on them, and so did the map's
    rgbd = yaml.safe_load((out / "table2" / "test1_rgbd" / "metrics.yaml").read_text())
    assert rgbd["odometry_filter"]["motions"] >= 0.8 * rgbd["raw"]["frames"]
    assert rgbd["odom"]["frames"] == rgbd["raw"]["frames"] and rgbd["source"]["odometry"] is True
    assert rgbd["cons"]["frames"] == rgbd["raw"]["frames"] and rgbd["consensus"]["radius_m"] > 0
    assert rgbd["offline"]["frames"] == rgbd["raw"]["frames"] and rgbd["offline_consensus"]["config"]["future_s"] > 0
    header = (out / "table2" / "test1_rgbd" / "errors.csv").read_text().splitlines()[0]
    assert "cons_support" in header and "offline_support" in header
    assert rgbd["icp"]["translation_median_m"] < 0.5
    # the gate keeps some of the training season's colour (val; 24 training frames are few for its 15
    # statistics) and drops all of winter's (test2)
    gates = {split: yaml.safe_load((out / "table2" / f"{split}_rgbd-gated" / "metrics.yaml").read_text())["source"]
             ["gated"] for split in ("val", "test2")}
    assert gates["val"]["familiar_frames"] > gates["test2"]["familiar_frames"] == 0
    stamps, T = read_tum(out / "relocalize" / "test1_pf.tum")
    assert len(stamps) > 5 and np.all(np.diff(stamps) > 0)
    streamed = yaml.safe_load((out / "relocalize_map" / "test1_eval" / "metrics.yaml").read_text())
    assert streamed["source"]["odometry"] is True and streamed["icp"]["translation_median_m"] < 0.5

    report = (out / "report.md").read_text()
    assert "calibration error against the simulator's truth" in report
    assert "| Proposed |" in report and "calib-lidar-cam" in report and "relocalize" in report

    # one learning-curve point on the demo's dataset: 12 of its training frames, then the same point is read back
    curve = tmp_path / "curve"
    argv = [sys.executable, "-m", "fusionloc.tools.learning_curve", str(out / "dataset"), "-o", str(curve),
            "--frames", "12", "--preset", "tiny", "--splits", "val", "test1"]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    run_config = yaml.safe_load((curve / "f12_114x64-c64_s0" / "run_rgbd" / "config.yaml").read_text())
    assert run_config["train_frames"] == 12
    rows = (curve / "curve.csv").read_text().splitlines()
    assert len(rows) == 1 + 13 * 2 and rows[1].startswith("12,114x64-c64,0,PoseNet,val,")
    assert (curve / "curve_114x64-c64.png").stat().st_size > 1000
    summary = (curve / "curve.md").read_text()
    assert "| 114x64-c64 | 12 | Proposed, range only |" in summary
    assert "| 114x64-c64 | 12 | PoseNet+Depth, range only + consensus |" in summary
    again = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "train-reloc" not in again.stdout and "eval-reloc" not in again.stdout
    assert (curve / "curve.csv").read_text().splitlines() == rows
    # a trained point whose Table 2 is missing is evaluated again, not retrained
    (curve / "f12_114x64-c64_s0" / "table2" / "test1_rgbd-range" / "metrics.yaml").unlink()
    partial = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert partial.returncode == 0 and "train-reloc" not in partial.stdout and "eval-reloc" in partial.stdout
    assert (curve / "curve.csv").read_text().splitlines() == rows
    # so is a Table 2 written without the odometry (no consensus section)
    metrics = curve / "f12_114x64-c64_s0" / "table2" / "val_rgbd" / "metrics.yaml"
    older = yaml.safe_load(metrics.read_text())
    del older["cons"]
    metrics.write_text(yaml.safe_dump(older))
    older_run = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert older_run.returncode == 0 and "train-reloc" not in older_run.stdout and "eval-reloc" in older_run.stdout
    assert (curve / "curve.csv").read_text().splitlines() == rows


def test_learning_curve_bad_input(tmp_path, capsys):
    from fusionloc.tools.learning_curve import main

    assert main([str(tmp_path), "-o", str(tmp_path / "c"), "--frames", "10"]) == 1
    assert not (tmp_path / "c").exists()
    with pytest.raises(SystemExit):
        main([str(tmp_path), "-o", str(tmp_path / "c"), "--frames", "10", "--inputs", "114x64:200"])
    # --merge with an earlier curve.csv that is not one: a one-line error naming the file, nothing trained or written
    (tmp_path / "dataset.yaml").write_text("fusionloc_dataset: 1\n")
    broken = tmp_path / "c" / "curve.csv"
    broken.parent.mkdir()
    broken.write_text("frames,input,seed\nten,114x64-c64,0\n")
    capsys.readouterr()
    assert main([str(tmp_path), "-o", str(tmp_path / "c"), "--frames", "10", "--merge"]) == 1
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and f"{broken} line 2: expected the columns frames, input" in error
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["curve.csv"]
