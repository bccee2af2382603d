"""``make lint`` type-checks calls across packages: a wrong argument type passed from one package to
another, planted in a copy of a package, fails mypy through the same link tree the Makefile uses."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from typecheck_tree import REPO, link_tree, package_dirs  # noqa: E402

PLANTED = '''"""A module that calls another package wrongly."""

from fusionloc.calib.camera import CameraModel, pinhole

good: CameraModel = pinhole(640, 480, 500.0, 500.0, 320.0, 240.0)
wrong_argument = pinhole("640", 480, 500.0, 500.0, 320.0, 240.0)
wrong_result: int = pinhole(640, 480, 500.0, 500.0, 320.0, 240.0)
'''


def test_tree_links_every_package() -> None:
    assert {"calib", "dataset", "reloc", "sim", "tools", "bench"} <= set(package_dirs())


def test_mypy_fails_on_a_wrong_call_across_packages(tmp_path: Path) -> None:
    pytest.importorskip("mypy")
    dataset_copy = tmp_path / "dataset_copy"
    shutil.copytree(REPO / "dataset", dataset_copy, ignore=shutil.ignore_patterns("__pycache__"))
    (dataset_copy / "planted.py").write_text(PLANTED)
    link_tree(tmp_path / "tree", replace={"dataset": dataset_copy})
    env = {**os.environ, "MYPYPATH": str(tmp_path / "tree")}
    out = subprocess.run([sys.executable, "-m", "mypy", "--config-file", str(REPO / "pyproject.toml"),
                          "--cache-dir", str(tmp_path / "cache"), "-m", "fusionloc.dataset.planted"],
                         capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    errors = [line for line in out.stdout.splitlines() if ": error:" in line]
    assert out.returncode == 1, out.stdout + out.stderr
    # one error on each wrong line (an argument, a returned type), none on the good one
    assert len(errors) == 2, errors
    assert "planted.py:6:" in errors[0] and "[arg-type]" in errors[0], errors
    assert "planted.py:7:" in errors[1] and "[assignment]" in errors[1], errors
