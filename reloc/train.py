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
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.optim.swa_utils import AveragedModel, update_bn
from torch.utils.data import DistributedSampler
from tqdm import tqdm

from fusionloc.atomic import write_text_atomic
from fusionloc.dataset.layout import read_dataset_yaml, read_manifest, stored_frames
from fusionloc.errors import OutputExistsError, TrainingError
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
from fusionloc.reloc.distributed import DistContext, default_threads, init_distributed
from fusionloc.reloc.googlenet import load_torchvision_weights, read_state_dict
from fusionloc.reloc.inference import label_errors, predict_labels
from fusionloc.reloc.loss import PoseLoss
from fusionloc.reloc.posenet import HEAD_NAMES, PoseNet
from fusionloc.reloc.run_config import CONFIG_FILE, TrainConfig, check_resume, write_config
from fusionloc.rng import seed_everything

log = logging.getLogger(__name__)

METRICS_FILE = "metrics.csv"
METRIC_COLUMNS = ("epoch", "loss", *(f"loss_{h}" for h in HEAD_NAMES), "s_x", "s_q", "val_median_m",
                  "val_median_deg", "images_per_s", "epoch_s")
MIN_POSITION_SCALE_M = 1.0
COSINE_FLOOR = 0.01


def to_channels_last(module: nn.Module) -> nn.Module:
    """``module`` with its 4-D weights in channels-last (NHWC) memory, in place."""
    return module.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # the stubs lack the keyword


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


@dataclass
class _Session:
    """Everything one training run holds between epochs."""

    cfg: TrainConfig
    ctx: DistContext
    device: torch.device
    run_dir: Path
    net: PoseNet
    criterion: PoseLoss
    trained: nn.Module            # the module the batches go through (DDP-wrapped under torchrun)
    optimizer: torch.optim.Optimizer
    scaler: torch.amp.GradScaler
    norm: Normalization
    positions_m: Tensor
    frames: dict[str, object] | None
    train_set: PoseDataset
    sampler: DistributedSampler[int]
    loader: Any
    val_loader: Any
    averaged: AveragedModel | None
    rows: list[dict[str, Any]]
    start_epoch: int = 0
    best_epoch: int = 0
    best_value: float = math.inf
    payload: dict[str, Any] | None = None
    started_s: float = field(default_factory=time.perf_counter)  # when this process began its epochs


def _device(cfg: TrainConfig, ctx: DistContext) -> torch.device:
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
    return device


def _start(cfg: TrainConfig, ctx: DistContext, resume: bool, overwrite: bool) -> _Session:
    """Data, network, loss and optimizer of a new run, or of a resumed one from its last checkpoint."""
    device = _device(cfg, ctx)
    pretrained = read_state_dict(cfg.pretrained) if cfg.pretrained and not resume else None
    run_dir = Path(cfg.run_dir)
    if resume and not (run_dir / LAST).is_file():
        raise TrainingError(f"{run_dir / LAST}: nothing to resume (no checkpoint_last.pt)")
    seed_everything(cfg.seed)
    checkpoint = load_checkpoint(run_dir / LAST) if resume else None
    if checkpoint is not None:
        check_resume(cfg, checkpoint["config"], run_dir / LAST)
        norm = Normalization.from_state(checkpoint["normalization"])
    else:
        norm = compute_normalization(cfg.dataset, cfg.train_split, cfg.channels, (cfg.resize[0], cfg.resize[1]),
                                     cfg.train_frames, cfg.range_encoding, cfg.colour_encoding)
    resize_wh = (cfg.resize[0], cfg.resize[1])
    augment = Augmentation(cfg.color_jitter, cfg.rgb_dropout, cfg.shadows, cfg.random_erasing)
    train_set = PoseDataset(cfg.dataset, cfg.train_split, cfg.channels, resize_wh, cfg.crop, norm, True, cfg.seed,
                            augment, cfg.train_frames, range_encoding=cfg.range_encoding,
                            colour_encoding=cfg.colour_encoding)
    val_set = (PoseDataset(cfg.dataset, cfg.val_split, cfg.channels, resize_wh, cfg.crop, norm, False,
                           range_encoding=cfg.range_encoding, colour_encoding=cfg.colour_encoding)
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
    module: nn.Module = TrainModule(net, criterion).to(device)
    if cfg.channels_last:
        to_channels_last(module)
    if ctx.world_size > 1 and device.type == "cuda":
        module = nn.SyncBatchNorm.convert_sync_batchnorm(module)
    optimizer = torch.optim.Adam(module.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scaler = torch.amp.GradScaler("cuda", enabled=cfg.amp and device.type == "cuda")
    progress = ([], 0, 0, math.inf) if checkpoint is None else _restore(checkpoint, net, criterion, optimizer, scaler)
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
    rows, start_epoch, best_epoch, best_value = progress
    return _Session(cfg, ctx, device, run_dir, net, criterion, trained, optimizer, scaler, norm, positions_m,
                    frames, train_set, sampler,
                    make_loader(train_set, cfg.batch_size // ctx.world_size, cfg.workers, pin, sampler),
                    make_loader(val_set, cfg.batch_size, cfg.workers, pin) if val_set is not None else None,
                    averaged, rows, start_epoch, best_epoch, best_value)


def _restore(checkpoint: dict[str, Any], net: PoseNet, criterion: PoseLoss, optimizer: torch.optim.Optimizer,
             scaler: torch.amp.GradScaler) -> tuple[list[dict[str, Any]], int, int, float]:
    """A resumed run's weights, optimizer and RNG states; returns its metrics rows, epochs done, best
    epoch and best value."""
    net.load_state_dict(checkpoint["model"])
    criterion.load_state_dict(checkpoint["criterion"])
    optimizer.load_state_dict(checkpoint["optimizer"])
    scaler.load_state_dict(checkpoint["scaler"])
    restore_rng_state(checkpoint["rng"])
    return list(checkpoint["metrics"]), checkpoint["epoch"], checkpoint["best_epoch"], checkpoint["best_value"]


def _train_epoch(s: _Session, epoch: int) -> dict[str, Any]:
    """One pass over the training split; returns the epoch's metrics row (without validation)."""
    cfg, ctx, device = s.cfg, s.ctx, s.device
    pin = device.type == "cuda"
    autocast_dtype = torch.float16 if device.type == "cuda" else torch.bfloat16
    s.sampler.set_epoch(epoch)
    s.train_set.set_epoch(epoch)
    for group in s.optimizer.param_groups:
        group["lr"] = epoch_lr(cfg, epoch)
    _set_train_mode(s.trained, cfg.freeze_bn)
    sums = torch.zeros(1 + len(HEAD_NAMES), dtype=torch.float64)
    seen = 0
    t0 = time.perf_counter()
    bar = tqdm(total=len(s.sampler) * ctx.world_size, unit="img", desc=f"epoch {epoch + 1}/{cfg.epochs}",
               disable=not (cfg.progress and ctx.is_main), leave=False, dynamic_ncols=True)
    for step, (images, xyz, q) in enumerate(s.loader):
        images, xyz, q = (t.to(device, non_blocking=pin) for t in (images, xyz, q))
        if cfg.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        with torch.autocast(device_type=device.type, dtype=autocast_dtype, enabled=cfg.amp):
            total, per_head = s.trained(images, xyz, q)
        values = torch.stack([total.detach(), *(h.detach() for h in per_head)]).double().cpu()
        if ctx.world_size > 1:
            dist.all_reduce(values)
            values /= ctx.world_size
        if not torch.isfinite(values).all():
            last = s.run_dir / LAST
            raise TrainingError(f"loss is not finite ({values[0].item()}) at epoch {epoch + 1} step {step + 1}: "
                                f"training stopped; last good checkpoint: {last if last.exists() else 'none yet'} "
                                "(lower --lr or check the labels)")
        s.optimizer.zero_grad(set_to_none=True)
        s.scaler.scale(total).backward()
        s.scaler.step(s.optimizer)
        s.scaler.update()
        batch = len(images) * ctx.world_size
        sums += values * batch
        seen += batch
        bar.update(batch)
        bar.set_postfix(loss=f"{values[0].item():.3f}")
    bar.close()
    epoch_s = time.perf_counter() - t0
    means = (sums / max(seen, 1)).tolist()
    return {"epoch": epoch + 1, "loss": means[0],
            **{f"loss_{h}": v for h, v in zip(HEAD_NAMES, means[1:], strict=True)},
            "s_x": s.criterion.s_x.item() if cfg.learn_weights else None,
            "s_q": s.criterion.s_q.item() if cfg.learn_weights else None,
            "val_median_m": None, "val_median_deg": None,
            "images_per_s": seen / epoch_s, "epoch_s": epoch_s}


def _finish_epoch(s: _Session, epoch: int, row: dict[str, Any]) -> None:
    """Rank 0 after an epoch: validation, the best epoch, the weight average, checkpoints and metrics."""
    cfg = s.cfg
    if s.val_loader is not None:
        err_m, err_deg = label_errors(*predict_labels(s.net, s.val_loader, s.device))
        row["val_median_m"], row["val_median_deg"] = float(np.median(err_m)), float(np.median(err_deg))
    s.rows.append(row)
    value = row["val_median_m"] if s.val_loader is not None else row["loss"]
    is_best = value < s.best_value
    if is_best:
        s.best_epoch, s.best_value = epoch + 1, value
    if s.averaged is not None and epoch >= cfg.epochs - cfg.swa_epochs:
        s.averaged.update_parameters(s.net)   # running mean of the weights after each averaged epoch
    s.payload = {"config": cfg.to_dict(), "epoch": epoch + 1, "model": s.net.state_dict(),
                 "criterion": s.criterion.state_dict(), "optimizer": s.optimizer.state_dict(),
                 "scaler": s.scaler.state_dict(), "normalization": s.norm.to_state(),
                 "train_positions_m": s.positions_m, "stored_frames": s.frames, "metrics": s.rows,
                 "best_epoch": s.best_epoch,
                 "best_value": s.best_value, "rng": capture_rng_state()}
    if s.averaged is not None:
        s.payload["swa"] = s.averaged.state_dict()
    save_checkpoint(s.run_dir / LAST, s.payload)
    if is_best:
        copy_checkpoint(s.run_dir / LAST, s.run_dir / BEST)
    write_text_atomic(s.run_dir / METRICS_FILE, _format_metrics(s.rows))
    done = epoch + 1 - s.start_epoch  # epochs of this process, validation and checkpoints included
    eta_min = (time.perf_counter() - s.started_s) / done * (cfg.epochs - epoch - 1) / 60
    log.info("epoch %d/%d: loss %.4f, val median %s m / %s deg, %.1f img/s, ETA %.1f min", epoch + 1, cfg.epochs,
             row["loss"], _fmt(row["val_median_m"]), _fmt(row["val_median_deg"]), row["images_per_s"], eta_min)


def _train(cfg: TrainConfig, ctx: DistContext, resume: bool, overwrite: bool) -> TrainResult:
    s = _start(cfg, ctx, resume, overwrite)
    for epoch in range(s.start_epoch, cfg.epochs):
        row = _train_epoch(s, epoch)
        if ctx.is_main:
            _finish_epoch(s, epoch, row)
        if ctx.world_size > 1:
            dist.barrier()
    swa_value = None
    if s.averaged is not None and s.start_epoch < cfg.epochs:
        assert s.payload is not None
        swa_value = _finish_average(s.averaged, s.train_set, s.loader, s.val_loader, s.device, s.payload, s.run_dir,
                                    cfg.epochs)
    if ctx.world_size > 1:
        dist.barrier()
    return TrainResult(s.run_dir, cfg.epochs, s.best_epoch, s.best_value, s.rows, swa_value)


def _finish_average(averaged: AveragedModel, train_set: PoseDataset, loader: Any, val_loader: Any,
                    device: torch.device, payload: dict[str, Any], run_dir: Path, epochs: int) -> float | None:
    """Re-estimate the averaged network's batch-norm statistics with one pass over the training split
    (the mean of weights has no running statistics of its own), validate it and write checkpoint_swa.pt."""
    net = averaged.module
    assert isinstance(net, PoseNet)
    train_set.set_epoch(epochs)       # crops of their own, not those of any training epoch
    update_bn(loader, net, device)
    value = None
    if val_loader is not None:
        err_m, err_deg = label_errors(*predict_labels(net, val_loader, device))
        value = float(np.median(err_m))
        log.info("weight average of the last epochs: val median %.3f m / %.3f deg", value, np.median(err_deg))
    save_checkpoint(run_dir / SWA, {**{k: v for k, v in payload.items() if k not in ("swa", "optimizer")},
                                    "model": net.state_dict(), "swa_val_median_m": value})
    return value


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"
