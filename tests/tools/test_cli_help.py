"""Every console script answers --help (exit 0) and bad usage (exit 2)."""

import subprocess
import sys

import pytest

SCRIPTS = ["calib_lidar_cam", "build_dataset", "export_poses", "train_reloc", "eval_reloc", "relocalize", "build_map",
           "sim_rig", "learning_curve", "retrieve_poses"]


@pytest.mark.parametrize("module", SCRIPTS)
def test_help_and_bad_usage(module):
    cmd = [sys.executable, "-m", f"fusionloc.tools.{module}"]
    ok = subprocess.run([*cmd, "--help"], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert "usage:" in ok.stdout
    bad = subprocess.run([*cmd, "--no-such-flag"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2
    assert "error" in bad.stderr.lower()


def test_entry_points_are_installed():
    from importlib.metadata import entry_points

    names = {ep.name for ep in entry_points(group="console_scripts") if ep.value.startswith("fusionloc.")}
    assert {s.replace("_", "-") for s in SCRIPTS} == names   # every installed command is tested above
