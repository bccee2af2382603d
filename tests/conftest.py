"""Shared fixtures: the real test data folder (skips with a reason when absent)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path | None:
    """``$FUSIONLOC_TEST_DATA`` or ``../shared/data`` beside the repository, if it exists."""
    env = os.environ.get("FUSIONLOC_TEST_DATA")
    candidates = [Path(env)] if env else []
    candidates.append(REPO_ROOT.parent / "shared" / "data")
    for path in candidates:
        if path.is_dir():
            return path
    return None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    path = shared_data_dir()
    if path is None:
        pytest.skip("real test data not found: set FUSIONLOC_TEST_DATA or place shared/data beside the repo")
    return path


@pytest.fixture(scope="session")
def kitti_dir(shared_data: Path) -> Path:
    path = shared_data / "kitti" / "training"
    if not path.is_dir():
        pytest.skip(f"{path} missing: KITTI test frames not available")
    return path
