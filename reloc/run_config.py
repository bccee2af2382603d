"""A training run's configuration: ``TrainConfig``, saved as ``RUN/config.yaml`` beside every
checkpoint and reloaded by ``eval-reloc``, ``relocalize`` and ``--resume``."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import yaml

from fusionloc.atomic import write_text_atomic
from fusionloc.config import config_from_dict, config_to_dict, read_yaml_mapping
from fusionloc.errors import TrainingError
from fusionloc.reloc.augment import Augmentation
from fusionloc.reloc.data import channel_count, check_colour_encoding, check_range_encoding
from fusionloc.reloc.posenet import MIN_CROP_PX

CONFIG_FILE = "config.yaml"
LR_SCHEDULES = ("constant", "cosine")
# Fields that may change when a run is resumed; all others must match the checkpoint.
RESUMABLE_FIELDS = ("epochs", "workers", "device", "threads", "progress", "dataset", "run_dir")


@dataclass
class TrainConfig:
    """Everything a training run depends on (saved as RUN/config.yaml)."""

    dataset: str = ""
    run_dir: str = ""
    channels: str = "rgbd"
    train_split: str = "train"
    train_frames: int = 0  # train on this many evenly spaced frames of train_split; 0 = all of them
    val_split: str | None = None
    epochs: int = 30
    batch_size: int = 32
    lr: float = 1e-4
    lr_schedule: str = "constant"  # or "cosine" (epoch_lr)
    weight_decay: float = 0.0
    beta: float = 500.0
    learn_weights: bool = False
    resize: list[int] = field(default_factory=lambda: [455, 256])  # W, H
    crop: int = 224
    pretrained: str | None = None
    seed: int = 0
    device: str = "cpu"
    amp: bool = False
    channels_last: bool = True  # NHWC weights and batches: faster convolutions on CPUs (make bench)
    workers: int = 2
    threads: int = 0  # torch intra-op threads per process; 0 = the process's share of the cores
    freeze_bn: bool = False  # batch norm uses running statistics (small batches, fine-tuning)
    dropout_aux: float = 0.7
    dropout: float = 0.5
    color_jitter: float = 0.0  # strength of the random colour map (reloc/augment.py)
    rgb_dropout: float = 0.0  # probability of training an RGB-D sample on range alone
    shadows: float = 0.0  # probability of random shadow polygons on a sample's RGB
    random_erasing: float = 0.0  # probability of erasing one random rectangle of a sample (reloc/augment.py)
    range_encoding: str = "metres"  # or "metres-filled", "inverse", "inverse-filled" (reloc/data.py, encode_range)
    colour_encoding: str = "rgb"  # or "gradient" (reloc/data.py, encode_colour)
    swa_epochs: int = 0  # average the weights of the last N epochs into checkpoint_swa.pt; 0 = off
    progress: bool = True

    def validate(self) -> TrainConfig:
        channel_count(self.channels)
        if not self.dataset:
            raise TrainingError("dataset: no dataset folder given")
        if not self.run_dir:
            raise TrainingError("run_dir: no run folder given (-o RUN)")
        if len(self.resize) != 2 or min(self.resize) <= 0:
            raise TrainingError(f"resize: expected [W, H] > 0, got {self.resize}")
        if not MIN_CROP_PX <= self.crop <= min(self.resize):
            raise TrainingError(f"crop: expected {MIN_CROP_PX} <= crop <= {min(self.resize)} (resize "
                                f"{self.resize[0]}x{self.resize[1]}), got {self.crop}")
        if self.train_frames < 0:
            raise TrainingError(f"train_frames: expected 0 (all) or a number of frames, got {self.train_frames}")
        for name in ("epochs", "batch_size"):
            if getattr(self, name) <= 0:
                raise TrainingError(f"{name}: expected a positive integer, got {getattr(self, name)}")
        if not (self.lr > 0 and math.isfinite(self.lr)) or not self.beta > 0:
            raise TrainingError(f"lr, beta: expected positive finite values, got {self.lr}, {self.beta}")
        if not (self.weight_decay >= 0 and math.isfinite(self.weight_decay)):
            raise TrainingError(f"weight_decay: expected a finite value >= 0, got {self.weight_decay}")
        for name in ("dropout", "dropout_aux"):
            if not 0 <= getattr(self, name) < 1:
                raise TrainingError(f"{name}: expected a probability in [0, 1), got {getattr(self, name)}")
        # raises on values outside [0, 1]
        Augmentation(self.color_jitter, self.rgb_dropout, self.shadows, self.random_erasing)
        check_range_encoding(self.range_encoding)
        check_colour_encoding(self.colour_encoding)
        if self.colour_encoding != "rgb" and (self.color_jitter > 0 or self.shadows > 0):
            raise TrainingError(f"color_jitter, shadows: they change RGB values, and colour_encoding "
                                f"{self.colour_encoding!r} has none; expected 0, got "
                                f"{self.color_jitter}, {self.shadows}")
        if not 0 <= self.swa_epochs <= self.epochs:
            raise TrainingError(f"swa_epochs: expected 0 .. epochs ({self.epochs}), got {self.swa_epochs}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise TrainingError(f"lr_schedule: expected one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if self.device not in ("cpu", "cuda"):
            raise TrainingError(f"device: expected 'cpu' or 'cuda', got {self.device!r}")
        if self.device == "cuda" and not torch.cuda.is_available():
            raise TrainingError("device: 'cuda' requested but torch sees no CUDA device")
        return self

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: object, source: str = "config") -> TrainConfig:
        return config_from_dict(cls, data, source)


def read_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Mapping from a YAML config file (safe loader)."""
    return read_yaml_mapping(path)


def write_config(path: str | os.PathLike[str], cfg: TrainConfig) -> None:
    write_text_atomic(path, yaml.safe_dump(cfg.to_dict(), sort_keys=False))


def check_resume(cfg: TrainConfig, saved: dict[str, Any], path: Path) -> None:
    diff = [f"{k}: {saved.get(k)!r} -> {v!r}" for k, v in cfg.to_dict().items()
            if k not in RESUMABLE_FIELDS and saved.get(k) != v]
    if diff:
        raise TrainingError(f"{path}: cannot resume with a different setup ({'; '.join(diff)})")
