"""PoseNet training loop: Adam, per-epoch checkpoints and metrics, resume, DDP under torchrun.

Run folder::

    RUN/config.yaml           the resolved TrainConfig (reloadable with ``train-reloc --config``)
    RUN/metrics.csv           per epoch: losses per head, validation median errors, images/s
    RUN/checkpoint_last.pt    after every epoch (model, optimizer, RNG states, sampler epoch)
    RUN/checkpoint_best.pt    lowest validation median translation error (or training loss
                              when there is no validation split)
    RUN/checkpoint_swa.pt     with ``swa_epochs`` N > 0: the mean of the weights after each of the
                              last N epochs, batch-norm statistics re-estimated on the training
                              split (stochastic weight averaging, Izmailov et al. 2018)

Determinism: the sample order of epoch ``e`` is ``DistributedSampler``'s permutation seeded with
``seed + e`` (also with one process), random crops are seeded by (seed, epoch, index), and the
RNG states are saved with every checkpoint, so ``resume`` continues bit-identically on CPU.
Under ``torchrun`` every process trains on its share of each global batch (gradients averaged
by DDP) and rank 0 alone writes files.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import yaml
from torch import Tensor, nn
from torch.optim.swa_utils import AveragedModel, update_bn
from torch.utils.data import DistributedSampler
from tqdm import tqdm

from fusionloc.atomic import write_text_atomic
from fusionloc.dataset.layout import read_dataset_yaml, read_manifest, stored_frames
from fusionloc.errors import FormatError, OutputExistsError, TrainingError
from fusionloc.reloc.augment import Augmentation
from fusionloc.reloc.checkpoint import (
    BEST,
    LAST,
    SWA,
    capture_rng_state,
    copy_checkpoint,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from fusionloc.reloc.data import Normalization, PoseDataset, channel_count, compute_normalization, make_loader
from fusionloc.reloc.googlenet import load_torchvision_weights, read_state_dict
from fusionloc.reloc.inference import pose_errors, predict_labels
from fusionloc.reloc.loss import PoseLoss
from fusionloc.reloc.posenet import HEAD_NAMES, MIN_CROP_PX, PoseNet
from fusionloc.rng import seed_everything

log = logging.getLogger(__name__)

CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.csv"
METRIC_COLUMNS = ("epoch", "loss", *(f"loss_{h}" for h in HEAD_NAMES), "s_x", "s_q", "val_median_m",
                  "val_median_deg", "images_per_s", "epoch_s")
MIN_POSITION_SCALE_M = 1.0
LR_SCHEDULES = ("constant", "cosine")
COSINE_FLOOR = 0.01
# Fields that may change when a run is resumed; all others must match the checkpoint.
RESUMABLE_FIELDS = ("epochs", "workers", "device", "threads", "progress", "dataset", "run_dir")


@dataclass
class TrainConfig:
    """Everything a training run depends on (saved as RUN/config.yaml)."""

    dataset: str = ""
    run_dir: str = ""
    channels: str = "rgbd"
    train_split: str = "train"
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
    workers: int = 2
    threads: int = 0  # torch intra-op threads per process; 0 = the process's share of the cores
    freeze_bn: bool = False  # batch norm uses running statistics (small batches, fine-tuning)
    dropout_aux: float = 0.7
    dropout: float = 0.5
    color_jitter: float = 0.0  # strength of the random colour map (reloc/augment.py)
    rgb_dropout: float = 0.0  # probability of training an RGB-D sample on range alone
    shadows: float = 0.0  # probability of random shadow polygons on a sample's RGB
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
        for name in ("epochs", "batch_size"):
            if getattr(self, name) <= 0:
                raise TrainingError(f"{name}: expected a positive integer, got {getattr(self, name)}")
        if not (self.lr > 0 and math.isfinite(self.lr)) or not self.beta > 0:
            raise TrainingError(f"lr, beta: expected positive finite values, got {self.lr}, {self.beta}")
        Augmentation(self.color_jitter, self.rgb_dropout, self.shadows)  # raises on values outside [0, 1]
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
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> TrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise FormatError(f"{source}: unknown config keys {unknown} (known: {sorted(known)})")
        defaults = cls()
        for key, value in data.items():
            if not _same_kind(getattr(defaults, key), value):
                raise FormatError(f"{source}: {key}: expected a value like {getattr(defaults, key)!r}, got {value!r}")
        for key, value in data.items():
            setattr(defaults, key, float(value) if isinstance(getattr(defaults, key), float) else value)
        defaults.resize = list(defaults.resize)
        return defaults


def _same_kind(default: Any, value: Any) -> bool:
    """Whether a config ``value`` has the type of the field's ``default`` (None = optional string)."""
    if default is None:
        return value is None or isinstance(value, str)
    if isinstance(default, bool) or isinstance(value, bool):
        return isinstance(default, bool) and isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, (int, float))
    if isinstance(default, list):
        return isinstance(value, list) and len(value) == len(default) and all(type(v) is int for v in value)
    return isinstance(value, type(default))


def read_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Mapping from a YAML config file (safe loader)."""
    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except OSError as err:
        raise FormatError(f"{path}: cannot read config ({err.strerror})") from err
    except yaml.YAMLError as err:
        raise FormatError(f"{path}: invalid YAML ({str(err).splitlines()[0]})") from err
    if not isinstance(data, dict):
        raise FormatError(f"{path}: expected a mapping of config keys")
    return data


def write_config(path: str | os.PathLike[str], cfg: TrainConfig) -> None:
    write_text_atomic(path, yaml.safe_dump(cfg.to_dict(), sort_keys=False))


@dataclass(frozen=True)
class DistContext:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> DistContext:
    """Join the process group when started by torchrun (WORLD_SIZE > 1): gloo on CPU, nccl on CUDA."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device == "cuda" else "gloo")
    return DistContext(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")),
                       int(os.environ.get("LOCAL_WORLD_SIZE", str(world))))


def default_threads(ctx: DistContext, workers: int) -> int:
    """Intra-op threads: this process's share of the cores, leaving one per loader worker."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // ctx.local_world_size - workers // 2)


class TrainModule(nn.Module):
    """PoseNet and its loss in one module, so DDP also averages the learned loss weights."""

    def __init__(self, net: PoseNet, criterion: PoseLoss) -> None:
        super().__init__()
        self.net = net
        self.criterion = criterion

    def forward(self, images: Tensor, xyz: Tensor, q: Tensor) -> tuple[Tensor, list[Tensor]]:
        outputs = self.net(images)
        return self.criterion([(x.float(), qq.float()) for x, qq in outputs], xyz, q)


@dataclass(frozen=True)
class TrainResult:
    run_dir: Path
    epochs_done: int
    best_epoch: int
    best_value: float
    metrics: list[dict[str, Any]]
    swa_value: float | None = None  # validation median (m) of the averaged weights, when averaged


def _format_metrics(rows: list[dict[str, Any]]) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=METRIC_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row.get(k) is None else row[k]) for k in METRIC_COLUMNS})
    return out.getvalue()


def _prepare_run_dir(cfg: TrainConfig, resume: bool, overwrite: bool) -> Path:
    run_dir = Path(cfg.run_dir)
    outputs = [run_dir / n for n in (CONFIG_FILE, METRICS_FILE, LAST, BEST)]
    if resume:
        return run_dir
    present = [p.name for p in outputs if p.exists()]
    if present and not overwrite:
        raise OutputExistsError(f"{run_dir}: holds a run ({', '.join(present)}); pass --overwrite or --resume")
    for path in outputs:
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
    run_dir.mkdir(parents=True, exist_ok=True)
    return run_dir


def _check_resume(cfg: TrainConfig, saved: dict[str, Any], path: Path) -> None:
    diff = [f"{k}: {saved.get(k)!r} -> {v!r}" for k, v in cfg.to_dict().items()
            if k not in RESUMABLE_FIELDS and saved.get(k) != v]
    if diff:
        raise TrainingError(f"{path}: cannot resume with a different setup ({'; '.join(diff)})")


def epoch_lr(cfg: TrainConfig, epoch: int) -> float:
    """Learning rate of ``epoch`` (0-based): constant, or cosine annealing (Loshchilov & Hutter 2017)
    from ``lr`` to ``COSINE_FLOOR * lr`` over the run's epochs (a function of the epoch alone, so a
    resumed run continues the same curve)."""
    if cfg.lr_schedule == "constant":
        return cfg.lr
    floor = COSINE_FLOOR * cfg.lr
    return floor + (cfg.lr - floor) * 0.5 * (1.0 + math.cos(math.pi * epoch / max(cfg.epochs - 1, 1)))


def position_scale_m(positions_m: Tensor) -> Tensor:
    """Per-axis spread (3,) of the training positions in m, at least MIN_POSITION_SCALE_M."""
    return positions_m.std(dim=0, unbiased=False).clamp(min=MIN_POSITION_SCALE_M).float()


def _set_train_mode(module: nn.Module, freeze_bn: bool) -> None:
    module.train()
    if freeze_bn:
        for m in module.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.eval()


def _check_channels(cfg: TrainConfig, split: str) -> None:
    if cfg.channels == "rgbd" and not (Path(cfg.dataset) / split / "range").is_dir():
        raise TrainingError(f"{Path(cfg.dataset) / split}: no range/ folder for --channels rgbd "
                            "(use --channels rgb or a dataset with range images)")


def train(cfg: TrainConfig, resume: bool = False, overwrite: bool = False) -> TrainResult:
    """Train (or resume) the run described by ``cfg``; returns the metrics of every epoch."""
    cfg.validate()
    ctx = init_distributed(cfg.device)
    try:
        return _train(cfg, ctx, resume, overwrite)
    finally:
        if ctx.world_size > 1 and dist.is_initialized():
            dist.destroy_process_group()


def _train(cfg: TrainConfig, ctx: DistContext, resume: bool, overwrite: bool) -> TrainResult:
    if cfg.batch_size % ctx.world_size:
        raise TrainingError(f"batch_size: {cfg.batch_size} is not divisible by the {ctx.world_size} processes")
    torch.set_num_threads(cfg.threads or default_threads(ctx, cfg.workers))
    device = torch.device(f"cuda:{ctx.local_rank}" if cfg.device == "cuda" else "cpu")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    for split in (cfg.train_split, cfg.val_split):
        if split is not None:
            read_manifest(cfg.dataset, split)
            _check_channels(cfg, split)
    pretrained = read_state_dict(cfg.pretrained) if cfg.pretrained and not resume else None
    run_dir = Path(cfg.run_dir)
    if resume and not (run_dir / LAST).is_file():
        raise TrainingError(f"{run_dir / LAST}: nothing to resume (no checkpoint_last.pt)")
    seed_everything(cfg.seed)
    checkpoint = load_checkpoint(run_dir / LAST) if resume else None
    if checkpoint is not None:
        _check_resume(cfg, checkpoint["config"], run_dir / LAST)
        norm = Normalization.from_state(checkpoint["normalization"])
    else:
        norm = compute_normalization(cfg.dataset, cfg.train_split, cfg.channels, tuple(cfg.resize))
    resize_wh = (cfg.resize[0], cfg.resize[1])
    train_set = PoseDataset(cfg.dataset, cfg.train_split, cfg.channels, resize_wh, cfg.crop, norm, True, cfg.seed,
                            Augmentation(cfg.color_jitter, cfg.rgb_dropout, cfg.shadows))
    val_set = (PoseDataset(cfg.dataset, cfg.val_split, cfg.channels, resize_wh, cfg.crop, norm, False)
               if cfg.val_split else None)
    positions_m = torch.from_numpy(train_set.reader.manifest.T_world_cam[:, :3, 3].copy())
    # how the dataset stored its frames travels with the weights, for relocalizing raw recordings
    dataset_yaml = Path(cfg.dataset) / "dataset.yaml"
    frames = stored_frames(read_dataset_yaml(cfg.dataset), str(dataset_yaml)) if dataset_yaml.is_file() else None
    net = PoseNet(channel_count(cfg.channels), cfg.dropout_aux, cfg.dropout)
    if pretrained is not None:
        left = load_torchvision_weights(net, pretrained, source=str(cfg.pretrained))
        log.info("loaded %s; %d head tensors start from random init", cfg.pretrained, len(left))
    net.set_position_scale(position_scale_m(positions_m))
    if ctx.is_main:
        _prepare_run_dir(cfg, resume, overwrite)
    if ctx.world_size > 1:
        dist.barrier()
    criterion = PoseLoss(cfg.beta, cfg.learn_weights)
    module = TrainModule(net, criterion).to(device)
    if ctx.world_size > 1 and device.type == "cuda":
        module = nn.SyncBatchNorm.convert_sync_batchnorm(module)
    optimizer = torch.optim.Adam(module.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scaler = torch.amp.GradScaler("cuda", enabled=cfg.amp and device.type == "cuda")
    rows: list[dict[str, Any]] = []
    start_epoch, best_epoch, best_value = 0, 0, math.inf
    if checkpoint is not None:
        net.load_state_dict(checkpoint["model"])
        criterion.load_state_dict(checkpoint["criterion"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        scaler.load_state_dict(checkpoint["scaler"])
        restore_rng_state(checkpoint["rng"])
        rows = list(checkpoint["metrics"])
        start_epoch, best_epoch, best_value = checkpoint["epoch"], checkpoint["best_epoch"], checkpoint["best_value"]
    averaged = AveragedModel(net) if cfg.swa_epochs and ctx.is_main else None
    if averaged is not None and checkpoint is not None and "swa" in checkpoint:
        averaged.load_state_dict(checkpoint["swa"])
    trained: nn.Module = module
    if ctx.world_size > 1:
        device_ids = [device.index] if device.type == "cuda" else None
        trained = nn.parallel.DistributedDataParallel(module, device_ids=device_ids)
    if ctx.is_main:
        write_config(run_dir / CONFIG_FILE, cfg)

    sampler: DistributedSampler[int] = DistributedSampler(train_set, num_replicas=ctx.world_size, rank=ctx.rank,
                                                          shuffle=True, seed=cfg.seed)
    pin = device.type == "cuda"
    loader = make_loader(train_set, cfg.batch_size // ctx.world_size, cfg.workers, pin, sampler)
    val_loader = make_loader(val_set, cfg.batch_size, cfg.workers, pin) if val_set is not None else None
    autocast_dtype = torch.float16 if device.type == "cuda" else torch.bfloat16

    for epoch in range(start_epoch, cfg.epochs):
        sampler.set_epoch(epoch)
        train_set.set_epoch(epoch)
        for group in optimizer.param_groups:
            group["lr"] = epoch_lr(cfg, epoch)
        _set_train_mode(trained, cfg.freeze_bn)
        sums = torch.zeros(1 + len(HEAD_NAMES), dtype=torch.float64)
        seen = 0
        t0 = time.perf_counter()
        bar = tqdm(total=len(sampler) * ctx.world_size, unit="img", desc=f"epoch {epoch + 1}/{cfg.epochs}",
                   disable=not (cfg.progress and ctx.is_main), leave=False, dynamic_ncols=True)
        for step, (images, xyz, q) in enumerate(loader):
            images, xyz, q = (t.to(device, non_blocking=pin) for t in (images, xyz, q))
            with torch.autocast(device_type=device.type, dtype=autocast_dtype, enabled=cfg.amp):
                total, per_head = trained(images, xyz, q)
            values = torch.stack([total.detach(), *(h.detach() for h in per_head)]).double().cpu()
            if ctx.world_size > 1:
                dist.all_reduce(values)
                values /= ctx.world_size
            if not torch.isfinite(values).all():
                last = run_dir / LAST
                raise TrainingError(f"loss is not finite ({values[0].item()}) at epoch {epoch + 1} step {step + 1}: "
                                    f"training stopped; last good checkpoint: {last if last.exists() else 'none yet'} "
                                    "(lower --lr or check the labels)")
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(total).backward()
            scaler.step(optimizer)
            scaler.update()
            batch = len(images) * ctx.world_size
            sums += values * batch
            seen += batch
            bar.update(batch)
            bar.set_postfix(loss=f"{values[0].item():.3f}")
        bar.close()
        epoch_s = time.perf_counter() - t0
        means = (sums / max(seen, 1)).tolist()
        row: dict[str, Any] = {"epoch": epoch + 1, "loss": means[0],
                               **{f"loss_{h}": v for h, v in zip(HEAD_NAMES, means[1:], strict=True)},
                               "s_x": criterion.s_x.item() if cfg.learn_weights else None,
                               "s_q": criterion.s_q.item() if cfg.learn_weights else None,
                               "val_median_m": None, "val_median_deg": None,
                               "images_per_s": seen / epoch_s, "epoch_s": epoch_s}
        if ctx.is_main:
            if val_loader is not None:
                err_m, err_deg = pose_errors(*predict_labels(net, val_loader, device))
                row["val_median_m"], row["val_median_deg"] = float(np.median(err_m)), float(np.median(err_deg))
            rows.append(row)
            value = row["val_median_m"] if val_loader is not None else row["loss"]
            is_best = value < best_value
            if is_best:
                best_epoch, best_value = epoch + 1, value
            if averaged is not None and epoch >= cfg.epochs - cfg.swa_epochs:
                averaged.update_parameters(net)   # running mean of the weights after each averaged epoch
            payload = {"config": cfg.to_dict(), "epoch": epoch + 1, "model": net.state_dict(),
                       "criterion": criterion.state_dict(), "optimizer": optimizer.state_dict(),
                       "scaler": scaler.state_dict(), "normalization": norm.to_state(),
                       "train_positions_m": positions_m, "stored_frames": frames, "metrics": rows,
                       "best_epoch": best_epoch,
                       "best_value": best_value, "rng": capture_rng_state()}
            if averaged is not None:
                payload["swa"] = averaged.state_dict()
            save_checkpoint(run_dir / LAST, payload)
            if is_best:
                copy_checkpoint(run_dir / LAST, run_dir / BEST)
            write_text_atomic(run_dir / METRICS_FILE, _format_metrics(rows))
            log.info("epoch %d/%d: loss %.4f, val median %s m / %s deg, %.1f img/s", epoch + 1, cfg.epochs,
                     row["loss"], _fmt(row["val_median_m"]), _fmt(row["val_median_deg"]), row["images_per_s"])
        if ctx.world_size > 1:
            dist.barrier()
    swa_value = None
    if averaged is not None and start_epoch < cfg.epochs:
        swa_value = _finish_average(averaged, train_set, loader, val_loader, device, payload, run_dir, cfg.epochs)
    if ctx.world_size > 1:
        dist.barrier()
    return TrainResult(run_dir, cfg.epochs, best_epoch, best_value, rows, swa_value)


def _finish_average(averaged: AveragedModel, train_set: PoseDataset, loader: Any, val_loader: Any,
                    device: torch.device, payload: dict[str, Any], run_dir: Path, epochs: int) -> float | None:
    """Re-estimate the averaged network's batch-norm statistics with one pass over the training split
    (the mean of weights has no running statistics of its own), validate it and write checkpoint_swa.pt."""
    net = averaged.module
    train_set.set_epoch(epochs)       # crops of their own, not those of any training epoch
    update_bn(loader, net, device)
    value = None
    if val_loader is not None:
        err_m, err_deg = pose_errors(*predict_labels(net, val_loader, device))
        value = float(np.median(err_m))
        log.info("weight average of the last epochs: val median %.3f m / %.3f deg", value, np.median(err_deg))
    save_checkpoint(run_dir / SWA, {**{k: v for k, v in payload.items() if k not in ("swa", "optimizer")},
                                    "model": net.state_dict(), "swa_val_median_m": value})
    return value


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"
