"""Training and evaluation samples from a fusionloc dataset (manifest + RGB and range PNGs).

A sample is ``(image (C,S,S) float32, xyz (3,) float32, q_wxyz (4,) float32)``: the RGB (and
range) channels, resized to ``resize_wh`` when stored at another size, cropped to ``S`` (random
in training; in evaluation centred, or ``crops`` crops spread across the width, a sample then
being (K,C,S,S)) and normalised with per-channel statistics of the training
split; RGB is scaled to [0, 1] and given in the run's colour encoding (the colour itself, or the
normalised gradient of the grey or of the illumination-invariant image: :func:`encode_colour`),
range by the run's range encoding to metres (0 = no return) or to inverse range (1/m, 0 = no
return, as for a return at infinity), either with or without the rows between the LiDAR's rings
filled (:func:`encode_range`), before normalisation.
Labels: camera position in the world minus the training split's mean position (computed in
float64: map coordinates can be large) and the unit quaternion on the w >= 0 hemisphere.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import DataLoader, Dataset, Sampler

from fusionloc.calib.transforms import poses_from_tq, quat_wxyz_from_xyzw, quat_xyzw_from_wxyz, tq_from_poses
from fusionloc.dataset.layout import Manifest, range_relpath_for, read_manifest
from fusionloc.errors import DatasetError, TrainingError
from fusionloc.reloc.augment import Augmentation, blank_colour

CHANNELS = {"rgb": 3, "rgbd": 4}
MM_PER_M = 1000.0
STATS_MAX_FRAMES = 256
RANGE_ENCODINGS = ("metres", "metres-filled", "inverse", "inverse-filled")
COLOUR_ENCODINGS = ("rgb", "gradient", "invariant")
# the gradient encoding divides the grey image's Sobel gradient by its mean magnitude over this window,
# plus a floor (Sobel units of a [0, 1] grey image) that keeps flat areas (sky, road) near zero
GRADIENT_WINDOW_PX = 9
GRADIENT_FLOOR = 0.01
LUMA_RGB = np.array([0.299, 0.587, 0.114], np.float32)  # ITU-R BT.601 grey
# the invariant encoding's weight a of log B (Maddern et al. 2014) solves 1/l_G = a/l_B + (1-a)/l_R for the
# wavelengths at which a camera's red, green and blue channels peak (typical values; a = 0.464)
INVARIANT_PEAKS_NM = (620.0, 540.0, 470.0)
INVARIANT_ALPHA = ((1 / INVARIANT_PEAKS_NM[1] - 1 / INVARIANT_PEAKS_NM[0])
                   / (1 / INVARIANT_PEAKS_NM[2] - 1 / INVARIANT_PEAKS_NM[0]))
INVARIANT_FLOOR = 0.5 / 255  # log of a value below this (a black 8-bit pixel) is taken at it
# a gap between returns of one column up to this fraction of the image height is filled: a 16-ring
# LiDAR's rings lie 2 deg apart, 4 % of a 54 deg field of view
FILL_MAX_GAP_FRACTION = 0.06


def check_range_encoding(encoding: str) -> str:
    if encoding not in RANGE_ENCODINGS:
        raise TrainingError(f"range_encoding: expected one of {RANGE_ENCODINGS}, got {encoding!r}")
    return encoding


def check_colour_encoding(encoding: str) -> str:
    if encoding not in COLOUR_ENCODINGS:
        raise TrainingError(f"colour_encoding: expected one of {COLOUR_ENCODINGS}, got {encoding!r}")
    return encoding


def encode_colour(rgb: NDArray[np.float32], encoding: str) -> NDArray[np.float32]:
    """The three colour channels (H,W,3) as the network sees them: the RGB values in [0, 1], or an image's
    Sobel gradient (g_x, g_y) and its magnitude |g|, each divided by the mean |g| over a
    ``GRADIENT_WINDOW_PX`` window plus ``GRADIENT_FLOOR``: of the grey image (``gradient``), or of the
    illumination-invariant image I = log G - a log B - (1 - a) log R (``invariant``; Maddern et al. 2014).
    Where a place's edges lie and which way they turn changes less between seasons than its values. In I
    any factor common to the three channels (exposure, shading; a power-law gamma only scales I) cancels,
    and so does a change of the light's colour along the daylight locus: a cast shadow looks as the sunlit
    ground beside it, so edges that move with the sun (shadows, lit and shaded sides) are not in it."""
    if check_colour_encoding(encoding) == "rgb":
        return rgb
    if encoding == "invariant":
        log_rgb = np.log(np.maximum(rgb, np.float32(INVARIANT_FLOOR)))
        a = np.float32(INVARIANT_ALPHA)
        image = log_rgb[..., 1] - a * log_rgb[..., 2] - (1 - a) * log_rgb[..., 0]
    else:
        image = rgb @ LUMA_RGB
    gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3)
    magnitude = np.sqrt(gx * gx + gy * gy)
    local = cv2.blur(magnitude, (GRADIENT_WINDOW_PX, GRADIENT_WINDOW_PX), borderType=cv2.BORDER_REFLECT)
    local += np.float32(GRADIENT_FLOOR)
    return np.stack([gx / local, gy / local, magnitude / local], axis=-1)


def fill_column_gaps(inverse_range: NDArray[np.float32], max_gap_px: int) -> NDArray[np.float32]:
    """``inverse_range`` (H,W) with each run of empty pixels (0) of a column that lies between two returns
    at most ``max_gap_px`` rows apart filled by linear interpolation of the two: inverse depth is an
    affine function of the image coordinates over a plane, so a facade or the road is filled exactly."""
    height = inverse_range.shape[0]
    rows = np.arange(height)[:, None]
    valid = inverse_range > 0
    above = np.maximum.accumulate(np.where(valid, rows, -1), axis=0)  # last return at or above each row
    below = np.minimum.accumulate(np.where(valid, rows, height)[::-1], axis=0)[::-1]  # first at or below
    fill = ~valid & (above >= 0) & (below < height) & (below - above <= max_gap_px)
    cols = np.broadcast_to(np.arange(inverse_range.shape[1]), inverse_range.shape)
    lo, hi = inverse_range[np.maximum(above, 0), cols], inverse_range[np.minimum(below, height - 1), cols]
    t = (rows - above) / np.maximum(below - above, 1)
    out = inverse_range.copy()
    out[fill] = (lo + (hi - lo) * t)[fill]
    return out


def encode_range(range_m: NDArray[np.float32], encoding: str) -> NDArray[np.float32]:
    """The range channel (H,W) as the network sees it: metres, or inverse range 1/r (1/m; no return is 0,
    as a return at infinity, where in metres it reads as the nearest possible return); ``-filled``: with
    the gaps between rings filled in inverse range (:func:`fill_column_gaps`), then back in metres."""
    if encoding == "metres":
        return range_m
    inverse = np.divide(1.0, range_m, out=np.zeros_like(range_m), where=range_m > 0)
    if encoding.endswith("-filled"):
        inverse = fill_column_gaps(inverse, max(1, round(FILL_MAX_GAP_FRACTION * range_m.shape[0])))
    if encoding.startswith("inverse"):
        return inverse
    return np.divide(1.0, inverse, out=np.zeros_like(inverse), where=inverse > 0)


def channel_count(channels: str) -> int:
    if channels not in CHANNELS:
        raise TrainingError(f"channels: expected 'rgb' or 'rgbd', got {channels!r}")
    return CHANNELS[channels]


@dataclass(frozen=True)
class Normalization:
    """Per-channel mean/std of the training split (RGB in [0,1], range in m) and its mean position."""

    mean: NDArray[np.float32]  # (C,)
    std: NDArray[np.float32]  # (C,)
    position_mean_m: NDArray[np.float64]  # (3,)

    def to_state(self) -> dict[str, torch.Tensor]:
        return {"mean": torch.from_numpy(self.mean.copy()), "std": torch.from_numpy(self.std.copy()),
                "position_mean_m": torch.from_numpy(self.position_mean_m.copy())}

    @classmethod
    def from_state(cls, state: dict[str, torch.Tensor]) -> Normalization:
        return cls(state["mean"].numpy().astype(np.float32), state["std"].numpy().astype(np.float32),
                   state["position_mean_m"].numpy().astype(np.float64))


def labels_from_poses(T_world_cam: NDArray[np.float64],
                      position_mean_m: NDArray[np.float64]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """(xyz centred (N,3), q_wxyz (N,4) with w >= 0) as float32, centring done in float64."""
    t, q_xyzw = tq_from_poses(T_world_cam)
    q_wxyz = quat_wxyz_from_xyzw(q_xyzw)
    q_wxyz = np.where(q_wxyz[:, :1] < 0, -q_wxyz, q_wxyz)
    return (t - position_mean_m).astype(np.float32), q_wxyz.astype(np.float32)


def poses_from_labels(xyz: NDArray[np.floating], q_wxyz: NDArray[np.floating],
                      position_mean_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """T_world_cam (N,4,4) float64 from centred positions (N,3) and quaternions (N,4, normalised here)."""
    t = np.asarray(xyz, dtype=np.float64) + position_mean_m
    q = np.asarray(q_wxyz, dtype=np.float64)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(norm > 1e-12, q / np.maximum(norm, 1e-12), np.array([1.0, 0.0, 0.0, 0.0]))
    return poses_from_tq(t, quat_xyzw_from_wxyz(q))


def read_rgb(path: str | os.PathLike[str]) -> NDArray[np.uint8]:
    """RGB image (H,W,3) uint8 from a PNG/JPEG file."""
    image = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED) if os.path.isfile(path) else None
    if image is None:
        raise DatasetError(f"{path}: image missing or unreadable")
    if image.dtype != np.uint8:
        raise DatasetError(f"{path}: expected an 8-bit RGB image, got {image.dtype}")
    if image.ndim == 2:
        code = cv2.COLOR_GRAY2RGB
    else:
        code = cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB
    return np.asarray(cv2.cvtColor(image, code), dtype=np.uint8)


def read_range_mm(path: str | os.PathLike[str]) -> NDArray[np.uint16]:
    """Range image (H,W) uint16 in millimetres, 0 = no return."""
    image = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED) if os.path.isfile(path) else None
    if image is None:
        raise DatasetError(f"{path}: range PNG missing or unreadable")
    if image.dtype != np.uint16 or image.ndim != 2:
        raise DatasetError(f"{path}: expected a single-channel uint16 range PNG (mm), "
                           f"got {image.dtype} with shape {image.shape}")
    return np.asarray(image, dtype=np.uint16)


def stack_channels(rgb: NDArray[np.uint8], range_mm: NDArray[np.uint16] | None, resize_wh: tuple[int, int],
                   name: str = "frame", range_encoding: str = "metres", colour_encoding: str = "rgb"
                   ) -> NDArray[np.float32]:
    """(H,W,C) float32 at ``resize_wh``: RGB / 255 in ``colour_encoding`` and, if given, the range
    channel in ``range_encoding``."""
    width, height = resize_wh
    if range_mm is not None and range_mm.shape != rgb.shape[:2]:
        raise DatasetError(f"{name}: range image {range_mm.shape} and RGB image {rgb.shape[:2]} differ in size")
    if rgb.shape[:2] != (height, width):
        rgb = np.asarray(cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA), dtype=np.uint8)
        if range_mm is not None:  # nearest: never blend a return with "no return"
            range_mm = np.asarray(cv2.resize(range_mm, (width, height), interpolation=cv2.INTER_NEAREST),
                                  dtype=np.uint16)
    out = np.empty((height, width, 3 if range_mm is None else 4), np.float32)
    np.multiply(rgb, np.float32(1.0 / 255.0), out=out[..., :3])
    if colour_encoding != "rgb":
        out[..., :3] = encode_colour(out[..., :3], colour_encoding)
    if range_mm is not None:
        np.multiply(range_mm, np.float32(1.0 / MM_PER_M), out=out[..., 3])
        out[..., 3] = encode_range(out[..., 3], range_encoding)
    return out


def crop_offsets(shape_hw: tuple[int, int], crop: int, rng: np.random.Generator | None) -> tuple[int, int]:
    """(row, col) of a ``crop`` square: uniform when ``rng`` is given, else centred."""
    height, width = shape_hw
    if crop > height or crop > width:
        raise TrainingError(f"crop: {crop} px does not fit the resized image {width}x{height}")
    if rng is None:
        return (height - crop) // 2, (width - crop) // 2
    return int(rng.integers(0, height - crop + 1)), int(rng.integers(0, width - crop + 1))


def evaluation_crops(image_hwc: NDArray[np.float32], crop: int, count: int) -> list[NDArray[np.float32]]:
    """``count`` views of ``crop`` squares of ``image_hwc``, vertically centred, their left columns
    spread evenly from the left edge to the right one (count 1: the centre crop of crop_offsets)."""
    row, centre_col = crop_offsets(image_hwc.shape[:2], crop, None)
    cols = [centre_col] if count == 1 else np.linspace(0, image_hwc.shape[1] - crop, count).round().astype(int)
    return [image_hwc[row:row + crop, col:col + crop] for col in cols]


def to_tensor(image_hwc: NDArray[np.float32], norm: Normalization) -> torch.Tensor:
    """Normalised (C,H,W) float32 tensor."""
    image = (image_hwc - norm.mean) / norm.std
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))


def evaluation_input(image_hwc: NDArray[np.float32], crop: int, count: int, norm: Normalization) -> torch.Tensor:
    """The normalised network input of one evaluation image: its centre crop (C,S,S), or with ``count``
    > 1 the stack (count,C,S,S) of its :func:`evaluation_crops`."""
    tensors = [to_tensor(view, norm) for view in evaluation_crops(image_hwc, crop, count)]
    return tensors[0] if count == 1 else torch.stack(tensors)


class FrameReader:
    """Frames of one manifest at ``resize_wh``, (H,W,C) float32 before normalisation."""

    def __init__(self, root: str | os.PathLike[str], manifest: Manifest, channels: str,
                 resize_wh: tuple[int, int], range_encoding: str = "metres", colour_encoding: str = "rgb") -> None:
        self.root = Path(root)
        self.manifest = manifest
        self.use_range = channel_count(channels) == 4
        self.resize_wh = resize_wh
        self.range_encoding = check_range_encoding(range_encoding)
        self.colour_encoding = check_colour_encoding(colour_encoding)

    def __len__(self) -> int:
        return len(self.manifest)

    def load(self, index: int) -> NDArray[np.float32]:
        rgb_rel = self.manifest.rgb_paths[index]
        rgb = read_rgb(self.root / rgb_rel)
        range_mm = read_range_mm(self.root / range_relpath_for(rgb_rel)) if self.use_range else None
        return stack_channels(rgb, range_mm, self.resize_wh, str(self.root / rgb_rel), self.range_encoding,
                              self.colour_encoding)


class PoseDataset(Dataset):
    """Samples of one split; ``train`` selects random crops and applies ``augment`` (seeded by seed,
    epoch and index); ``range_only`` replaces the colour of every RGB-D sample by the training mean;
    in evaluation ``crops`` > 1 gives each sample as a (crops,C,S,S) stack of :func:`evaluation_crops`."""

    def __init__(self, root: str | os.PathLike[str], split: str, channels: str, resize_wh: tuple[int, int],
                 crop: int, norm: Normalization, train: bool, seed: int = 0,
                 augment: Augmentation | None = None, frames: int = 0, range_only: bool = False,
                 range_encoding: str = "metres", crops: int = 1, colour_encoding: str = "rgb") -> None:
        crop_offsets((resize_wh[1], resize_wh[0]), crop, None)
        if range_only and channel_count(channels) != 4:
            raise TrainingError(f"range only: needs rgbd samples, the channels are {channels!r}")
        if crops < 1 or (train and crops != 1):
            raise TrainingError(f"crops: expected 1 in training and >= 1 in evaluation, got {crops}")
        self.crops = crops
        self.range_only = range_only
        self.reader = FrameReader(root, read_manifest(root, split).evenly_spaced(frames), channels, resize_wh,
                                  range_encoding, colour_encoding)
        self.crop = crop
        self.norm = norm
        self.train = train
        self.seed = seed
        self.augment = augment if train and augment is not None and augment.active else None
        self.epoch = 0
        self.xyz, self.q_wxyz = labels_from_poses(self.reader.manifest.T_world_cam, norm.position_mean_m)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        image = self.reader.load(index)
        labels = torch.from_numpy(self.xyz[index]), torch.from_numpy(self.q_wxyz[index])
        if not self.train:
            if self.range_only:
                blank_colour(image, self.norm.mean)
            return evaluation_input(image, self.crop, self.crops, self.norm), *labels
        rng = np.random.default_rng((self.seed, self.epoch, index))
        row, col = crop_offsets(image.shape[:2], self.crop, rng)
        image = image[row:row + self.crop, col:col + self.crop]
        if self.augment is not None:
            image = self.augment.apply(image, rng, self.norm.mean)
        if self.range_only:
            blank_colour(image, self.norm.mean)
        return to_tensor(image, self.norm), *labels


def compute_normalization(root: str | os.PathLike[str], split: str, channels: str,
                          resize_wh: tuple[int, int], frames: int = 0, range_encoding: str = "metres",
                          colour_encoding: str = "rgb") -> Normalization:
    """Per-channel mean/std over up to ``STATS_MAX_FRAMES`` evenly spaced training frames (of the
    ``frames`` evenly spaced ones trained on; 0 = the whole split)."""
    reader = FrameReader(root, read_manifest(root, split).evenly_spaced(frames), channels, resize_wh, range_encoding,
                         colour_encoding)
    n = len(reader)
    picks = np.unique(np.linspace(0, n - 1, min(n, STATS_MAX_FRAMES)).round().astype(int))
    total = np.zeros(channel_count(channels))
    total_sq = np.zeros_like(total)
    count = 0
    for i in picks:
        pixels = reader.load(int(i)).reshape(-1, len(total)).astype(np.float64)
        total += pixels.sum(axis=0)
        total_sq += np.square(pixels).sum(axis=0)
        count += len(pixels)
    mean = total / count
    std = np.sqrt(np.maximum(total_sq / count - mean**2, 0.0))
    std = np.where(std > 1e-6, std, 1.0)  # a constant channel (e.g. no returns) is only centred
    position_mean_m = reader.manifest.T_world_cam[:, :3, 3].mean(axis=0)
    return Normalization(mean.astype(np.float32), std.astype(np.float32), position_mean_m)


def make_loader(dataset: Dataset, batch_size: int, workers: int, pin_memory: bool,
                sampler: Sampler | None = None, drop_last: bool = False) -> DataLoader:
    """DataLoader over ``dataset`` in ``sampler`` order (manifest order when None).

    OpenCV's thread pool does not survive ``fork``: a worker that touches it can deadlock. With
    worker processes, OpenCV threading is switched off in this process before they start (each
    worker decodes its own images, so decoding stays parallel).
    """
    if workers > 0:
        cv2.setNumThreads(0)
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, shuffle=False, num_workers=workers,
                      pin_memory=pin_memory, drop_last=drop_last)
