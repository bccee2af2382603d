"""Place retrieval: frames of another light find their own database frames; the CLI's output and errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from train_fixtures import write_tiny_dataset

from fusionloc.dataset.layout import read_manifest, write_manifest
from fusionloc.dataset.tum import read_tum
from fusionloc.reloc.retrieval import DESCRIPTOR_WH, RetrievalIndex
from fusionloc.tools.retrieve_poses import main


def _relit_copy(root: Path, split: str, name: str, gain: tuple[float, float, float], offset: float) -> None:
    """A split ``name`` with the frames and poses of ``split`` seen in another light (BGR gains, an offset)."""
    shutil.copytree(root / split, root / name)
    for png in (root / name / "rgb").iterdir():
        bgr = cv2.imread(str(png)).astype(np.float32)
        cv2.imwrite(str(png), np.clip(bgr * np.float32(gain) + offset, 0, 255).astype(np.uint8))
    manifest = read_manifest(root, split)
    write_manifest(root, name, [p.replace(f"{split}/", f"{name}/", 1) for p in manifest.rgb_paths],
                   manifest.T_world_cam)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = write_tiny_dataset(tmp_path_factory.mktemp("retrieval"), {"train": 12}, size_wh=(96, 64))
    _relit_copy(root, "train", "dusk", (0.5, 0.6, 0.8), 20.0)
    return root


def test_frames_in_another_light_retrieve_their_own_poses(dataset: Path) -> None:
    index = RetrievalIndex.from_split(dataset, "train", "gradient")
    assert index.descriptors.shape == (12, DESCRIPTOR_WH[0] * DESCRIPTOR_WH[1] * 3)
    assert index.size_wh == (96, 64)
    T, distance = index.query_split(dataset, "dusk")
    np.testing.assert_array_equal(T, read_manifest(dataset, "train").T_world_cam)
    # each relit frame is nearer its own frame than any other frame of the database is to it
    own, _ = index.query_split(dataset, "train")
    np.testing.assert_array_equal(own, T)
    d = np.linalg.norm(index.descriptors[:, None] - index.descriptors[None], axis=2)
    d[np.arange(12), np.arange(12)] = np.inf
    assert (distance < d.min(axis=1)).all()


def test_cli_writes_the_split_stamps_and_refuses_bad_input(dataset: Path, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "pred.tum"
    assert main([str(dataset), "--split", "dusk", "-o", str(out)]) == 0
    stamps, T = read_tum(out)
    np.testing.assert_array_equal(stamps, read_tum(dataset / "train" / "poses.tum")[0])
    np.testing.assert_allclose(T, read_manifest(dataset, "train").T_world_cam, atol=1e-6)
    capsys.readouterr()
    assert main([str(dataset), "--split", "dusk", "-o", str(out)]) == 1  # exists, no --overwrite
    assert str(out) in capsys.readouterr().err
    missing = tmp_path / "missing.tum"
    assert main([str(dataset), "--split", "absent", "-o", str(missing)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "absent" in err and not missing.exists()
