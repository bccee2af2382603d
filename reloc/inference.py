"""Load a trained run and predict camera poses (used by eval-reloc and relocalize).

``load_run(run_dir, device, which)`` returns a :class:`Predictor`; it predicts ``T_world_cam``
for a whole split (manifest order) or for single frames given at the dataset's stored size.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import DataLoader

from fusionloc.dataset.layout import read_manifest
from fusionloc.errors import TrainingError
from fusionloc.reloc.appearance import AppearanceModel, colour_features
from fusionloc.reloc.augment import blank_colour
from fusionloc.reloc.checkpoint import CHECKPOINTS, load_checkpoint
from fusionloc.reloc.data import (
    FrameReader,
    Normalization,
    PoseDataset,
    channel_count,
    check_colour_encoding,
    check_range_encoding,
    crop_offsets,
    evaluation_input,
    make_loader,
    poses_from_labels,
    stack_channels,
)
from fusionloc.reloc.posenet import PoseNet
from fusionloc.reloc.quaternion import angle_error_deg, hemisphere


def median_of_crops(xyz: NDArray[np.float64], q_wxyz: NDArray[np.float64]
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """One label per frame from the labels of its K crops, xyz (N,K,3) and q_wxyz (N,K,4): the
    coordinate-wise median of the positions, and of the unit quaternions turned to the hemisphere of
    the middle crop's (q and -q are one rotation), renormalised. A median, not a mean: a crop that
    sees a changed or misleading part of the view is outvoted instead of averaged in."""
    q_unit = q_wxyz / np.maximum(np.linalg.norm(q_wxyz, axis=2, keepdims=True), 1e-12)
    # hemisphere() flips by the dot product with the reference, so the wxyz order serves as well
    q_median = np.median([hemisphere(crops, crops[len(crops) // 2]) for crops in q_unit], axis=1)
    return np.median(xyz, axis=1), q_median / np.maximum(np.linalg.norm(q_median, axis=1, keepdims=True), 1e-12)


@torch.no_grad()
def predict_images(net: PoseNet, images: torch.Tensor) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Final-head (xyz (N,3), q_wxyz (N,4)) float64 of a batch (N,C,S,S), or of a batch of crop stacks
    (N,K,C,S,S) combined by :func:`median_of_crops`."""
    stacked = images.ndim == 5
    xyz, q = net(images.flatten(0, 1) if stacked else images)
    xyz_np, q_np = xyz.double().cpu().numpy(), q.double().cpu().numpy()
    if not stacked:
        return xyz_np, q_np
    frames, crops = images.shape[:2]
    return median_of_crops(xyz_np.reshape(frames, crops, 3), q_np.reshape(frames, crops, 4))


@torch.no_grad()
def predict_labels(net: PoseNet, loader: DataLoader, device: torch.device) -> tuple[NDArray[np.float64], ...]:
    """Final-head predictions over ``loader``: (xyz (N,3), q_wxyz (N,4), xyz_true, q_true), float64."""
    net.eval()
    parts: list[list[NDArray[np.float64]]] = [[], [], [], []]
    for images, xyz, q in loader:
        predicted = predict_images(net, images.to(device, non_blocking=True))
        for store, value in zip(parts, (*predicted, xyz.double().numpy(), q.double().numpy()), strict=True):
            store.append(value)
    return tuple(np.concatenate(p) for p in parts)


def label_errors(xyz_pred: NDArray[np.float64], q_pred_wxyz: NDArray[np.float64], xyz_true: NDArray[np.float64],
                 q_true_wxyz: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-frame translation error (m) and rotation error (deg) between predicted labels (the raw
    quaternion head, normalised here) and the true labels."""
    q_unit = q_pred_wxyz / np.maximum(np.linalg.norm(q_pred_wxyz, axis=1, keepdims=True), 1e-12)
    return np.linalg.norm(xyz_pred - xyz_true, axis=1), angle_error_deg(q_unit, q_true_wxyz)


class Predictor:
    """A trained PoseNet with the normalisation and label frame of its training split. ``range_only``
    (rgbd models trained with RGB dropout): every query's colour is replaced by the training mean colour,
    as RGB dropout did in training, so the network localises from the range channel alone, which another
    season's light and foliage change less than the colours. ``gated`` (the same models): only the colour
    of queries unlike every training frame is replaced (:mod:`fusionloc.reloc.appearance`). ``crops`` > 1:
    each query is that many crops spread across the width, their poses combined by
    :func:`median_of_crops` (one centre crop otherwise)."""

    def __init__(self, checkpoint: dict, device: str = "cpu", source: str = "checkpoint",
                 range_only: bool = False, gated: bool = False, crops: int = 1) -> None:
        cfg = checkpoint["config"]
        self.source = source
        self.channels: str = cfg["channels"]
        for flag, given in (("range-only", range_only), ("gated", gated)):
            if given and self.channels != "rgbd":
                raise TrainingError(f"{source}: {flag} queries need an rgbd model, this one is {self.channels}")
        if range_only and gated:
            raise TrainingError(f"{source}: a query is either range-only or gated, not both")
        if (range_only or gated) and not float(cfg.get("rgb_dropout", 0.0)) > 0:
            raise TrainingError(f"{source}: {'range-only' if range_only else 'gated'} queries need a network trained "
                                "with --rgb-dropout > 0; this one never saw a sample without its colour")
        if crops < 1:
            raise TrainingError(f"{source}: crops: expected at least 1, got {crops}")
        self.range_only = range_only
        self.gated = gated
        self.crops = crops
        self.train_dataset = Path(str(cfg.get("dataset") or ""))
        self.train_split: str = str(cfg.get("train_split", "train"))
        self.train_frames = int(cfg.get("train_frames", 0))
        self._appearance: AppearanceModel | None = None
        self._familiar: dict[tuple[str, str], NDArray[np.bool_]] = {}  # (dataset, split) -> split_familiar
        self.resize_wh: tuple[int, int] = (int(cfg["resize"][0]), int(cfg["resize"][1]))
        self.crop: int = int(cfg["crop"])
        # runs from before the field: metres
        self.range_encoding: str = check_range_encoding(str(cfg.get("range_encoding", "metres")))
        self.colour_encoding: str = check_colour_encoding(str(cfg.get("colour_encoding", "rgb")))
        self.norm = Normalization.from_state(checkpoint["normalization"])
        self.train_positions_m: NDArray[np.float64] = checkpoint["train_positions_m"].numpy().astype(np.float64)
        self.stored_frames: dict[str, object] | None = checkpoint.get("stored_frames")  # see dataset.layout
        self.device = torch.device(device)
        self.net = PoseNet(channel_count(self.channels), cfg["dropout_aux"], cfg["dropout"])
        self.net.load_state_dict(checkpoint["model"])
        self.net.to(self.device).eval()

    def check_dataset(self, dataset_dir: str | os.PathLike[str], split: str) -> None:
        """Raise :class:`TrainingError` when the split lacks the range channel the model needs."""
        if self.channels == "rgbd" and not (Path(dataset_dir) / split / "range").is_dir():
            raise TrainingError(f"{self.source}: model expects rgbd input but {Path(dataset_dir) / split} has no "
                                "range/ folder (train with --channels rgb or build the dataset with range)")

    def centre_crop(self, image_hwc: NDArray[np.float32]) -> NDArray[np.float32]:
        row, col = crop_offsets(image_hwc.shape[:2], self.crop, None)
        return image_hwc[row:row + self.crop, col:col + self.crop]

    def split_colour_features(self, dataset_dir: str | os.PathLike[str], split: str,
                              frames: int = 0) -> NDArray[np.float64]:
        """(N,15) colour statistics of the centre crop of each frame of ``split`` (``frames`` evenly
        spaced ones, 0 = all) at the network's input size."""
        reader = FrameReader(dataset_dir, read_manifest(dataset_dir, split).evenly_spaced(frames), "rgb",
                             self.resize_wh)
        return np.stack([colour_features(self.centre_crop(reader.load(i))) for i in range(len(reader))])

    def appearance(self, dataset_dir: str | os.PathLike[str] | None = None) -> AppearanceModel:
        """The appearance model of the frames the network was trained on, read from ``dataset_dir``
        (default: the run's own dataset) once."""
        if self._appearance is None:
            root = Path(dataset_dir) if dataset_dir is not None else self.train_dataset
            if not (root / self.train_split).is_dir():
                raise TrainingError(f"{self.source}: gated queries need the training split {self.train_split!r} "
                                    f"of the run's dataset, not found under {root} (give the dataset folder)")
            self._appearance = AppearanceModel.fit(self.split_colour_features(root, self.train_split,
                                                                              self.train_frames),
                                                   f"{root / self.train_split}")
        return self._appearance

    def split_familiar(self, dataset_dir: str | os.PathLike[str], split: str) -> NDArray[np.bool_]:
        """(N,) True where a frame of ``split`` looks like the training frames (a gated query gives it
        its colour); read once per split."""
        key = (str(dataset_dir), split)
        if key not in self._familiar:
            self._familiar[key] = self.appearance(dataset_dir).familiar(self.split_colour_features(dataset_dir, split))
        return self._familiar[key]

    def predict_split(self, dataset_dir: str | os.PathLike[str], split: str,
                      batch_size: int = 32, workers: int = 0) -> NDArray[np.float64]:
        """T_world_cam (N,4,4) float64 for every frame of ``split``, in manifest order; gated: the
        colour query where the frame is familiar (:meth:`split_familiar`), the range-only one elsewhere."""
        if not self.gated:
            return self._predict_split(dataset_dir, split, self.range_only, batch_size, workers)
        familiar = self.split_familiar(dataset_dir, split)
        T_colour = self._predict_split(dataset_dir, split, False, batch_size, workers)
        T_range = self._predict_split(dataset_dir, split, True, batch_size, workers)
        return np.where(familiar[:, None, None], T_colour, T_range)

    def _predict_split(self, dataset_dir: str | os.PathLike[str], split: str, range_only: bool,
                       batch_size: int, workers: int) -> NDArray[np.float64]:
        data = PoseDataset(dataset_dir, split, self.channels, self.resize_wh, self.crop, self.norm, train=False,
                           range_only=range_only, range_encoding=self.range_encoding, crops=self.crops,
                           colour_encoding=self.colour_encoding)
        self.check_dataset(dataset_dir, split)
        loader = make_loader(data, batch_size, workers, self.device.type == "cuda")
        xyz, q, _, _ = predict_labels(self.net, loader, self.device)
        return poses_from_labels(xyz, q, self.norm.position_mean_m)

    @torch.no_grad()
    def predict(self, rgb_uint8: NDArray[np.uint8],
                range_mm_uint16: NDArray[np.uint16] | None = None) -> NDArray[np.float64]:
        """T_world_cam (4,4) for one frame: ``rgb_uint8`` (H,W,3) and, for rgbd models, range (H,W) in mm."""
        rgb = np.asarray(rgb_uint8)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise TrainingError(f"rgb_uint8: expected (H,W,3) uint8, got {rgb.dtype} {rgb.shape}")
        if self.channels == "rgbd":
            if range_mm_uint16 is None:
                raise TrainingError(f"{self.source}: model expects rgbd input, range_mm_uint16 is missing")
            range_mm = np.asarray(range_mm_uint16)
            if range_mm.dtype != np.uint16 or range_mm.shape != rgb.shape[:2]:
                raise TrainingError(f"range_mm_uint16: expected {rgb.shape[:2]} uint16, "
                                    f"got {range_mm.dtype} {range_mm.shape}")
        else:
            range_mm = None
        image = stack_channels(rgb, range_mm, self.resize_wh, "frame", self.range_encoding, self.colour_encoding)
        familiar = True
        if self.gated:
            # the gate looks at the colour itself, as split_colour_features does, whatever the colour encoding
            colour = image if self.colour_encoding == "rgb" else stack_channels(rgb, None, self.resize_wh)
            familiar = bool(self.appearance().familiar(colour_features(self.centre_crop(colour)))[0])
        if self.range_only or not familiar:
            blank_colour(image, self.norm.mean)
        batch = evaluation_input(image, self.crop, self.crops, self.norm)[None].to(self.device)
        xyz, q = predict_images(self.net, batch)
        return poses_from_labels(xyz, q, self.norm.position_mean_m)[0]


def load_run(run_dir: str | os.PathLike[str], device: str = "cpu", which: str = "best",
             range_only: bool = False, gated: bool = False, crops: int = 1) -> Predictor:
    """Predictor from ``run_dir/checkpoint_<which>.pt`` (``which``: 'best', 'last' or 'swa'); ``crops``:
    test crops per query (see :class:`Predictor`)."""
    if which not in CHECKPOINTS:
        raise TrainingError(f"which: expected one of {sorted(CHECKPOINTS)}, got {which!r}")
    path = Path(run_dir) / CHECKPOINTS[which]
    return Predictor(load_checkpoint(path), device=device, source=str(path), range_only=range_only, gated=gated,
                     crops=crops)
