"""Faults while writing: a full disk under build-dataset and train-reloc, and kill -9 of either,
then a rerun. A clear one-line error, no half-written split or checkpoint taken as good, the source
untouched, and ``--resume`` giving what an uninterrupted run gives."""

from __future__ import annotations

import contextlib
import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest

from fusionloc.dataset.layout import read_manifest
from fusionloc.reloc.checkpoint import LAST, load_checkpoint
from fusionloc.sim.synth_drive import write_calibration_yaml, write_drive_bag
from fusionloc.tools import build_dataset, train_reloc


@contextlib.contextmanager
def small_disk(path: Path, size: str):
    """A tmpfs of ``size`` at ``path`` (skips where it cannot be mounted: not root, no CAP_SYS_ADMIN)."""
    path.mkdir()
    if os.geteuid() != 0:
        pytest.skip("a size-limited file system needs root to mount a tmpfs")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True,
                          text=True, check=False)
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip()})")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def _grow(path: Path, size: str) -> None:
    subprocess.run(["mount", "-o", f"remount,size={size}", str(path)], check=True)


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _same_split(a: Path, b: Path, split: str = "train") -> None:
    """The same manifest and, pixel for pixel, the same images (PNG levels may differ)."""
    assert (a / f"dataset_{split}.txt").read_text() == (b / f"dataset_{split}.txt").read_text()
    for sub in ("rgb", "range"):
        names = sorted(p.name for p in (a / split / sub).iterdir())
        assert names == sorted(p.name for p in (b / split / sub).iterdir())
        for name in names:
            pixels_a = cv2.imread(str(a / split / sub / name), cv2.IMREAD_UNCHANGED)
            pixels_b = cv2.imread(str(b / split / sub / name), cv2.IMREAD_UNCHANGED)
            assert pixels_a is not None and (pixels_a == pixels_b).all(), name


def _no_split(out: Path, split: str = "train") -> None:
    assert not (out / split).exists() and not (out / f"dataset_{split}.txt").exists()
    assert not (out / "dataset.yaml").exists() and not list(out.glob(".*.tmp"))


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    root = tmp_path_factory.mktemp("drive")
    truth = write_drive_bag(root / "drive.bag", "ros1", scans=20, sweep_s=0.0, points=1500, size=(240, 180))
    write_calibration_yaml(root / "calib.yaml", truth)
    return root


def _args(root: Path, out: Path, *extra: str) -> list[str]:
    return [str(root / "drive.bag"), "-o", str(out), "--split", "train", "--calib", str(root / "calib.yaml"),
            "--full-resolution", "--no-progress", "--workers", "0", *extra]


@pytest.fixture(scope="module")
def reference(drive, tmp_path_factory):
    out = tmp_path_factory.mktemp("reference") / "ds"
    assert build_dataset.main(_args(drive, out)) == 0
    return out


def test_full_disk_while_writing_a_split_then_resume(drive, reference, tmp_path, capsys):
    before = _digest(drive / "drive.bag")
    with small_disk(tmp_path / "disk", "400k") as disk:
        out = disk / "ds"
        assert build_dataset.main(_args(drive, out)) == 1
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "cannot write (no space left on the device" in err, err
        _no_split(out)
        partial = out / ".train.partial"
        assert not [p for p in partial.rglob("*") if p.name.endswith(".tmp")]
        for png in (partial / "rgb").glob("*.png"):  # every sample written is whole
            assert cv2.imread(str(png)) is not None
        _grow(disk, "64m")
        assert build_dataset.main(_args(drive, out, "--resume")) == 0
        _same_split(out, reference)
    assert _digest(drive / "drive.bag") == before


def _killed_after(cmd: list[str], ready, timeout_s: float = 120.0) -> None:
    """Run ``cmd`` and kill -9 it as soon as ``ready()`` holds; fails if it ends first."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    start = time.monotonic()
    try:
        while not ready():
            assert proc.poll() is None, "the run ended before it could be killed"
            assert time.monotonic() - start < timeout_s, "the run made no progress"
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL


def test_kill_9_during_a_build_then_rerun_and_resume(drive, reference, tmp_path, capsys):
    before = _digest(drive / "drive.bag")
    out = tmp_path / "ds"
    partial = out / ".train.partial"
    cmd = [sys.executable, "-m", "fusionloc.tools.build_dataset", *_args(drive, out, "--png-compression", "9")]
    _killed_after(cmd, lambda: len(list((partial / "rgb").glob("*.png"))) >= 2)
    _no_split(out)
    assert _digest(drive / "drive.bag") == before
    done = {p.name: p.stat().st_mtime_ns for p in (partial / "range").glob("*.png")
            if (partial / "rgb" / p.name).is_file()}
    assert 2 <= len(done) < len(read_manifest(reference, "train"))
    for png in (partial / "rgb").glob("*.png"):  # under a sample's name, only whole files
        assert cv2.imread(str(png)) is not None
    (partial / "rgb" / ".000099.png.x1y2.tmp").write_bytes(b"\x89PNG")  # a PNG write the kill cut short
    assert build_dataset.main(_args(drive, out, "--resume")) == 1  # other options than the killed build's
    assert "cannot resume, it was started with other bags or options" in capsys.readouterr().err
    assert build_dataset.main(_args(drive, out, "--resume", "--png-compression", "9")) == 0
    assert all((partial.parent / "train" / "range" / n).stat().st_mtime_ns == t for n, t in done.items())
    _same_split(out, reference)
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]
    assert not list((out / "train").rglob(".*.tmp"))
    assert _digest(drive / "drive.bag") == before


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("small")
    truth = write_drive_bag(root / "d.bag", "ros1", scans=4, sweep_s=0.0, points=800)
    write_calibration_yaml(root / "c.yaml", truth)
    out = root / "ds"
    assert build_dataset.main([str(root / "d.bag"), "-o", str(out), "--split", "train", "--calib",
                               str(root / "c.yaml"), "--size", "64x64", "--no-progress", "--workers", "0"]) == 0
    return out


def _train_args(dataset: Path, run: Path, *extra: str) -> list[str]:
    return [str(dataset), "-o", str(run), "--epochs", "2", "--batch-size", "2", "--crop", "64", "--resize", "64x64",
            "--workers", "0", "--threads", "1", "--no-progress", *extra]


def test_full_disk_while_writing_a_run(small_dataset, tmp_path, capsys):
    with small_disk(tmp_path / "disk", "1m") as disk:
        run = disk / "run"
        assert train_reloc.main(_train_args(small_dataset, run, "--epochs", "1")) == 1
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and f"{run / LAST}: cannot write the checkpoint" in err, err
        assert not (run / LAST).exists() and not [p for p in run.iterdir() if p.name.endswith(".tmp")]


def test_kill_9_during_training_then_resume(small_dataset, tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "fusionloc.tools.train_reloc", *_train_args(small_dataset, run)]
    _killed_after(cmd, lambda: (run / LAST).is_file())
    saved = load_checkpoint(run / LAST)  # what is there under the checkpoint's name is whole
    assert saved["epoch"] == 1
    stale = run / f".{LAST}.k1l2.tmp"  # a checkpoint write the kill cut short
    stale.write_bytes(b"PK")
    assert train_reloc.main(_train_args(small_dataset, run, "--resume")) == 0
    resumed = load_checkpoint(run / LAST)
    assert resumed["epoch"] == 2 and resumed["metrics"][0] == saved["metrics"][0]
    assert len((run / "metrics.csv").read_text().splitlines()) == 3 and not stale.exists()
