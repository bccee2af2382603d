"""The dataset layout written by ``build-dataset`` and read by training and evaluation.

::

    OUT/dataset.yaml                 everything needed to reproduce the dataset
    OUT/dataset_<split>.txt          PoseNet / Cambridge manifest (3 header lines, then
                                     ``<split>/rgb/<n>.png X Y Z W P Q R``, quaternion w first)
    OUT/<split>/rgb/<n>.png          camera image
    OUT/<split>/range/<n>.png        uint16 range in millimetres, 0 = no return (same name)
    OUT/<split>/poses.tum            camera optical frame in the world, header stamps
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from numpy.typing import NDArray

from fusionloc.atomic import write_text_atomic
from fusionloc.calib.transforms import poses_from_tq, quat_wxyz_from_xyzw, quat_xyzw_from_wxyz, tq_from_poses
from fusionloc.config import read_yaml_mapping
from fusionloc.errors import DatasetError

MANIFEST_HEADER = (
    "fusionloc dataset, PoseNet (Cambridge Landmarks) format\n"
    "ImageFile, Camera Position [X Y Z], Camera Orientation [W P Q R]\n"
    "\n"
)
RANGE_MM_PER_UNIT = 1.0  # uint16 PNG stores millimetres


def manifest_path(root: str | os.PathLike[str], split: str) -> Path:
    return Path(root) / f"dataset_{split}.txt"


def rgb_relpath(split: str, name: str) -> str:
    return f"{split}/rgb/{name}"


def range_relpath_for(rgb_relpath: str) -> str:
    """``<split>/rgb/<n>.png`` -> ``<split>/range/<n>.png``."""
    parts = rgb_relpath.split("/")
    if len(parts) < 3 or parts[-2] != "rgb":
        raise DatasetError(f"manifest path {rgb_relpath!r}: expected '<split>/rgb/<file>'")
    return "/".join([*parts[:-2], "range", parts[-1]])


@dataclass(frozen=True)
class Manifest:
    """One split's manifest: image paths relative to the dataset root and camera poses in the world."""

    rgb_paths: list[str]
    T_world_cam: NDArray[np.float64]  # (N,4,4)

    def __len__(self) -> int:
        return len(self.rgb_paths)

    @property
    def range_paths(self) -> list[str]:
        return [range_relpath_for(p) for p in self.rgb_paths]

    def evenly_spaced(self, n: int) -> Manifest:
        """``n`` frames spread evenly over the split, in order (all of them when ``n`` is 0 or more
        than there are)."""
        if n <= 0 or n >= len(self):
            return self
        picks = np.linspace(0, len(self) - 1, n).round().astype(int)
        return Manifest([self.rgb_paths[i] for i in picks], self.T_world_cam[picks])


def format_manifest(rgb_paths: list[str], T_world_cam: NDArray[np.float64]) -> str:
    t, q_xyzw = tq_from_poses(T_world_cam)
    q_wxyz = quat_wxyz_from_xyzw(q_xyzw)
    lines = [
        f"{p} {x[0]:.6f} {x[1]:.6f} {x[2]:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n"
        for p, x, q in zip(rgb_paths, t, q_wxyz, strict=True)
    ]
    return MANIFEST_HEADER + "".join(lines)


def write_manifest(root: str | os.PathLike[str], split: str, rgb_paths: list[str],
                   T_world_cam: NDArray[np.float64]) -> Path:
    path = manifest_path(root, split)
    write_text_atomic(path, format_manifest(rgb_paths, T_world_cam))
    return path


def read_manifest(root: str | os.PathLike[str], split: str) -> Manifest:
    """Parse ``dataset_<split>.txt``; every error names the file and line."""
    path = manifest_path(root, split)
    if not path.is_file():
        present = sorted(p.name for p in Path(root).glob("dataset_*.txt")) if Path(root).is_dir() else []
        raise DatasetError(f"{path}: split {split!r} not found (manifests present: {present or 'none'})")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as err:
        raise DatasetError(f"{path}: not a manifest text file (byte {err.start} is not UTF-8)") from err
    paths: list[str] = []
    rows: list[list[float]] = []
    for lineno, line in enumerate(lines[3:], 4):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 8:
            raise DatasetError(f"{path}:{lineno}: expected '<image> X Y Z W P Q R', got {len(parts)} fields")
        try:
            rows.append([float(v) for v in parts[1:]])
        except ValueError as err:
            raise DatasetError(f"{path}:{lineno}: pose is not numeric ({err})") from err
        paths.append(parts[0])
    if not paths:
        raise DatasetError(f"{path}: split {split!r} is empty")
    arr = np.asarray(rows)
    if not np.all(np.isfinite(arr)):
        raise DatasetError(f"{path}: NaN or inf in poses")
    q_xyzw = quat_xyzw_from_wxyz(arr[:, 3:])
    norms = np.linalg.norm(q_xyzw, axis=1)
    if np.any(norms < 1e-9):
        raise DatasetError(f"{path}:{4 + int(np.argmin(norms))}: zero quaternion")
    return Manifest(paths, poses_from_tq(arr[:, :3], q_xyzw / norms[:, None]))


def read_dataset_yaml(root: str | os.PathLike[str]) -> dict[str, object]:
    path = Path(root) / "dataset.yaml"
    if not path.is_file():
        raise DatasetError(f"{path}: not a fusionloc dataset (dataset.yaml missing)")
    return read_yaml_mapping(path, DatasetError)


def check_dataset_folder(root: str | os.PathLike[str]) -> dict[str, object]:
    """The ``dataset.yaml`` of a dataset folder about to be trained on, with a one-line error for a
    missing folder or metadata: its calibration, camera and range encoding make a run reproducible."""
    path = Path(root)
    if not path.exists():
        raise DatasetError(f"{path}: no such dataset folder")
    if not path.is_dir():
        raise DatasetError(f"{path}: not a folder (expected a dataset folder written by build-dataset)")
    if not (path / "dataset.yaml").is_file():
        raise DatasetError(f"{path / 'dataset.yaml'}: missing; a dataset's calibration, camera and range encoding "
                           "are what make a run reproducible (rebuild it with build-dataset)")
    return read_dataset_yaml(path)


def stored_frames(data: dict[str, object], source: str) -> dict[str, object] | None:
    """``{"size_wh": [W, H], "range_mode": "euclidean" | "z"}``: how a dataset (its ``dataset.yaml``
    mapping ``data``) stored its frames; None when it does not say."""
    if "stored_size" not in data:
        return None
    size = data["stored_size"]
    if not (isinstance(size, list) and len(size) == 2 and all(type(v) is int and v > 0 for v in size)):
        raise DatasetError(f"{source}: field 'stored_size' is {size!r}, expected [W, H] in pixels")
    range_info = data.get("range")
    mode = range_info.get("mode", "euclidean") if isinstance(range_info, dict) else "euclidean"
    if mode not in ("euclidean", "z"):
        raise DatasetError(f"{source}: range mode {mode!r}, expected 'euclidean' or 'z'")
    return {"size_wh": [int(size[0]), int(size[1])], "range_mode": mode}


def format_dataset_yaml(data: dict[str, object]) -> str:
    return yaml.safe_dump(data, sort_keys=False)


def write_dataset_yaml(root: str | os.PathLike[str], data: dict[str, object]) -> None:
    write_text_atomic(Path(root) / "dataset.yaml", format_dataset_yaml(data))
