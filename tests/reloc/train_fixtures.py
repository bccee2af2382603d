"""Tiny fusionloc datasets for the training tests: a textured scene seen from known poses."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from fusionloc.calib.transforms import from_rotvec
from fusionloc.dataset.layout import rgb_relpath, write_dataset_yaml, write_manifest
from fusionloc.dataset.tum import write_tum

MAP_OFFSET_M = np.array([4.5e5, 5.4e6, 30.0])  # UTM-like coordinates: centring must be float64


def scene_frame(x_m: float, size_wh: tuple[int, int], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """RGB (H,W,3) uint8 and range (H,W) uint16 mm of a striped wall seen from position ``x_m``."""
    width, height = size_wh
    cols = np.arange(width)[None, :] + 20.0 * x_m
    rows = np.arange(height)[:, None]
    base = 0.5 + 0.5 * np.sin(cols / 6.0) * np.cos(rows / 9.0)
    rgb = np.stack([base, np.roll(base, 3, axis=1), 0.3 + 0.4 * x_m * np.ones_like(base)], axis=-1)
    rgb = np.clip(rgb * 255 + rng.normal(0, 4, rgb.shape), 0, 255).astype(np.uint8)
    range_mm = np.broadcast_to((4000 + 500 * x_m + 10 * rows).astype(np.uint16), (height, width)).copy()
    range_mm[: height // 6] = 0  # sky: no return
    return rgb, range_mm


def write_tiny_dataset(root: Path, splits: dict[str, int] | None = None, size_wh: tuple[int, int] = (80, 64),
                       seed: int = 0, with_range: bool = True) -> Path:
    """Write ``root`` in the fusionloc layout with frames whose pose follows the image content."""
    rng = np.random.default_rng(seed)
    splits = splits or {"train": 8, "val": 4}
    for split, n in splits.items():
        xs = rng.uniform(0.0, 2.0, n)
        names, poses = [], []
        for i, x_m in enumerate(xs):
            name = f"{i:06d}.png"
            rgb, range_mm = scene_frame(float(x_m), size_wh, rng)
            (root / split / "rgb").mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / split / "rgb" / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            if with_range:
                (root / split / "range").mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(root / split / "range" / name), range_mm)
            names.append(rgb_relpath(split, name))
            poses.append(from_rotvec([0.0, 0.2 * x_m, 0.05], MAP_OFFSET_M + [x_m, 0.1 * x_m, 0.0]))
        T_world_cam = np.stack(poses)
        write_manifest(root, split, names, T_world_cam)
        write_tum(root / split / "poses.tum", np.arange(n, dtype=np.int64) * 100_000_000, T_world_cam)
    write_dataset_yaml(root, {"splits": sorted(splits), "image_size": list(size_wh)})
    return root


def tiny_training_args(dataset: Path, run: Path, channels: str, batch_size: int, rgb_dropout: bool = True) -> list[str]:
    """`train-reloc` arguments for one epoch at 80x64 on one thread; an rgbd run trains with RGB dropout 0.5
    (range-only and gated queries need it) unless ``rgb_dropout`` is False."""
    dropout = ["--rgb-dropout", "0.5"] if channels == "rgbd" and rgb_dropout else []
    return [str(dataset), "-o", str(run), "--channels", channels, *dropout, "--epochs", "1", "--batch-size",
            str(batch_size), "--resize", "80x64", "--crop", "64", "--workers", "0", "--no-progress", "--threads", "1"]
