"""`sim-rig` command line: a tiny run of each sub-command, and bad input -> one-line error, exit 1 or 2."""

from __future__ import annotations

import pytest

from fusionloc.tools.sim_rig import main

TINY = ["--resolution", "32x18", "--camera-hz", "10"]


def run(argv, capsys):
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def one_line_error(err):
    lines = [line for line in err.splitlines() if "error" in line]
    assert len(lines) == 1, err
    return lines[0]


def test_drive_and_sweep_run(tmp_path, capsys):
    code, out, _ = run(["drive", tmp_path / "d", "--frames", "1", "--condition", "test2", "--format", "mcap",
                        "--pedestrians", "1", *TINY], capsys)
    assert code == 0 and "/velodyne_points 1" in out
    assert (tmp_path / "d" / "recording" / "metadata.yaml").is_file()
    target = tmp_path / "board.yaml"
    target.write_text("width_m: 1.6\nheight_m: 1.4\nhole_radius_m: 0.2\nhole_spacing_x_m: 0.7\n"
                      "hole_spacing_y_m: 0.65\n", encoding="utf-8")
    code, out, _ = run(["calib-sweep", tmp_path / "s", "--poses", "1", "--target", target, "--extrinsic-seed", "3",
                        *TINY], capsys)
    assert code == 0 and "/velodyne_points 10" in out
    assert "hole_radius_m: 0.2" in (tmp_path / "s" / "truth.yaml").read_text(encoding="utf-8")


def test_existing_output_needs_overwrite(tmp_path, capsys):
    out = tmp_path / "d"
    out.mkdir()
    (out / "keep.txt").write_text("user data", encoding="utf-8")
    code, _, err = run(["drive", out, "--frames", "1", *TINY], capsys)
    assert code == 1 and str(out) in one_line_error(err) and "--overwrite" in err
    assert (out / "keep.txt").read_text(encoding="utf-8") == "user data"
    code, _, _ = run(["drive", out, "--frames", "1", "--overwrite", *TINY], capsys)
    assert code == 0 and not (out / "keep.txt").exists() and (out / "gt.tum").is_file()


def test_unwritable_output(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x", encoding="utf-8")
    code, _, err = run(["drive", blocker / "out", "--frames", "1", *TINY], capsys)
    assert code == 1 and str(blocker / "out") in one_line_error(err)
    code, _, err = run(["drive", blocker, "--frames", "1", *TINY], capsys)
    assert code == 1 and str(blocker) in one_line_error(err)
    assert blocker.read_text(encoding="utf-8") == "x"


@pytest.mark.parametrize("argv, field", [
    (["drive", "OUT", "--condition", "monsoon"], "condition"),
    (["drive", "OUT", "--resolution", "8x8"], "resolution"),
    (["drive", "OUT", "--sun=40,95"], "sun_deg"),
    (["calib-sweep", "OUT", "--target", "missing.yaml"], "missing.yaml"),
    (["calib-sweep", "OUT", "--target", "BAD"], "hole"),
])
def test_bad_values_exit_1(tmp_path, capsys, argv, field):
    bad = tmp_path / "BAD"
    bad.write_text("width_m: 1.0\nheight_m: 1.0\nhole_radius_m: 0.4\nhole_spacing_x_m: 0.5\nhole_spacing_y_m: 0.5\n",
                   encoding="utf-8")
    argv = [str(tmp_path / "out") if a == "OUT" else str(bad) if a == "BAD" else a for a in argv]
    argv = [str(tmp_path / a) if a == "missing.yaml" else a for a in argv]
    code, _, err = run(argv, capsys)
    line = one_line_error(err)
    assert code == 1 and field in line
    if "--target" in argv:
        assert "BAD" in line or "missing.yaml" in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("argv", [
    ["drive", "OUT", "--frames", "0"],
    ["drive", "OUT", "--frames", "ten"],
    ["drive", "OUT", "--resolution", "640"],
    ["drive", "OUT", "--resolution", "0x480"],
    ["drive", "OUT", "--camera-hz", "-5"],
    ["drive", "OUT", "--seed", "-1"],
    ["drive", "OUT", "--format", "ros3"],
    ["drive", "OUT", "--sun", "40"],
    ["calib-sweep", "OUT", "--poses", "0"],
    ["fly", "OUT"],
])
def test_bad_usage_exit_2(tmp_path, capsys, argv):
    argv = [str(tmp_path / "out") if a == "OUT" else a for a in argv]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "error" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
