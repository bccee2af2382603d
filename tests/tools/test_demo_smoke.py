"""The whole chain on tiny sizes: sweep -> calibration -> drives -> dataset -> training -> Table 2 -> relocalize."""

import re
import subprocess
import sys

import numpy as np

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
    for row in ("PoseNet", "PoseNet+Depth", "PoseNet+PF", "Proposed"):
        assert re.search(rf"^\| {re.escape(row)} \|", table2, re.MULTILINE), table2
    stamps, T = read_tum(out / "relocalize" / "test1_pf.tum")
    assert len(stamps) > 5 and np.all(np.diff(stamps) > 0)

    report = (out / "report.md").read_text()
    assert "calibration error against the simulator's truth" in report
    assert "| Proposed |" in report and "calib-lidar-cam" in report and "relocalize" in report
