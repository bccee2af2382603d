"""train-reloc speed: loader overhead, training images/s and inference latency on the CPU.

* ``train-loader-overhead``: one training step (batch 32, crop 112, rgbd, Adam) fed by the real
  loader (PNG decode, crop, normalise; 2 workers) against the same step on a batch already in
  memory, alternating the two on one model (medians). ``ratio`` = in-memory / real step time;
  the issue's target is overhead <= 1.10, i.e. ratio >= 0.909.
* ``train-images-per-s-cpu-crop64`` / ``-crop224``: train-reloc's step (real loader, channels-last
  weights and batches, the three heads' loss) at the demo's crop 64 and batch 16, and at the
  paper's crop 224 and batch 32, against a plain PyTorch loop over the same PoseNet in the same run
  (default layout, an in-memory batch, the final head's position and quaternion MSE, Adam);
  ``ratio`` = ours / plain images per second, the issue's target >= 1.
* ``infer-latency-cpu-ms``: one 4-channel 224x224 frame through the final head (eval, no grad);
  the paper (Jo et al. 2019) reports 5.9 ms per frame on a GTX 1070 GPU.

The dataset is synthetic: 455x256 textured RGB and range PNGs, stored at the training size.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import RandomSampler

from fusionloc.bench.common import BenchRow, check, median_seconds
from fusionloc.calib.transforms import from_rotvec
from fusionloc.dataset.layout import rgb_relpath, write_manifest
from fusionloc.reloc.data import PoseDataset, compute_normalization, make_loader
from fusionloc.reloc.loss import PoseLoss
from fusionloc.reloc.posenet import PoseNet
from fusionloc.reloc.train import TrainModule, to_channels_last

SIZE_WH = (455, 256)
BATCH = 32
OVERHEAD_LIMIT = 1.10
PAPER_GPU_MS = 5.9  # Jo et al. 2019, GTX 1070


def _write_dataset(root: Path, n: int, rng: np.random.Generator) -> None:
    width, height = SIZE_WH
    (root / "train" / "rgb").mkdir(parents=True)
    (root / "train" / "range").mkdir(parents=True)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    names, poses = [], []
    for i in range(n):
        phase = rng.uniform(0, 10)
        base = 127 + 60 * np.sin(xx / 17 + phase) * np.cos(yy / 23) + rng.normal(0, 8, (height, width))
        rgb = np.clip(np.stack([base, np.roll(base, 5, 1), base[::-1]], -1), 0, 255).astype(np.uint8)
        range_mm = (3000 + 20 * yy + 500 * phase).astype(np.uint16)
        range_mm[: height // 5] = 0
        cv2.imwrite(str(root / "train" / "rgb" / f"{i:06d}.png"), rgb)
        cv2.imwrite(str(root / "train" / "range" / f"{i:06d}.png"), range_mm)
        names.append(rgb_relpath("train", f"{i:06d}.png"))
        poses.append(from_rotvec([0, 0.1 * phase, 0], [phase, 0, 0]))
    write_manifest(root, "train", names, np.stack(poses))


def _trainer(channels_last: bool = False) -> tuple[TrainModule, torch.optim.Optimizer]:
    torch.manual_seed(0)
    module = TrainModule(PoseNet(4), PoseLoss()).train()
    if channels_last:
        to_channels_last(module)
    return module, torch.optim.Adam(module.parameters(), lr=1e-4)


def _step(module: TrainModule, optimizer: torch.optim.Optimizer, batch: tuple[torch.Tensor, ...]) -> None:
    total, _ = module(*batch)
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    optimizer.step()


def _paired_step_seconds(root: Path, crop: int, steps: int, workers: int, batch: int = BATCH,
                         channels_last: bool = False) -> tuple[float, float]:
    """Median seconds per step (real loader, in-memory batch), alternating the two on one model."""
    norm = compute_normalization(root, "train", "rgbd", SIZE_WH)
    data = PoseDataset(root, "train", "rgbd", SIZE_WH, crop, norm, train=True)
    loader = make_loader(data, batch, workers, pin_memory=False, sampler=RandomSampler(data), drop_last=True)
    module, optimizer = _trainer(channels_last)
    it = iter(loader)
    in_memory = next(it)
    _step(module, optimizer, in_memory)
    real_s, mem_s = [], []
    for _ in range(steps):
        start = time.perf_counter()
        images, xyz, q = next(it)
        if channels_last:  # as train-reloc does
            images = images.contiguous(memory_format=torch.channels_last)
        _step(module, optimizer, (images, xyz, q))
        real_s.append(time.perf_counter() - start)
        start = time.perf_counter()
        _step(module, optimizer, in_memory)
        mem_s.append(time.perf_counter() - start)
    return float(np.median(real_s)), float(np.median(mem_s))


def _plain_step_seconds(crop: int, batch: int, steps: int) -> float:
    """Median seconds per step of a plain PyTorch loop over the same PoseNet (see the module notes)."""
    torch.manual_seed(0)
    net = PoseNet(4).train()
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-4)
    images, xyz = torch.randn(batch, 4, crop, crop), torch.randn(batch, 3)
    q = torch.nn.functional.normalize(torch.randn(batch, 4), dim=1)

    def step() -> None:
        xyz_pred, q_pred = net(images)[-1]
        loss = torch.nn.functional.mse_loss(xyz_pred, xyz) + 500.0 * torch.nn.functional.mse_loss(q_pred, q)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return median_seconds(step, repeats=steps, warmup=1)


def _speed_row(root: Path, crop: int, batch: int, steps: int, workers: int) -> BenchRow:
    ours_s, _ = _paired_step_seconds(root, crop, steps, workers, batch, channels_last=True)
    plain_s = _plain_step_seconds(crop, batch, steps)
    ratio = plain_s / ours_s
    return BenchRow(f"train-images-per-s-cpu-crop{crop}", batch / ours_s, batch / plain_s,
                    f"img/s (b{batch} crop{crop}; ref: plain loop)", ratio, ">= 1.0", check(ratio, ">=", 1.0))


def _infer_ms(device: str) -> float:
    net = PoseNet(4).eval().to(device)
    x = torch.randn(1, 4, 224, 224, device=device)

    def once() -> None:
        with torch.no_grad():
            net(x)
        if device == "cuda":
            torch.cuda.synchronize()

    return 1000.0 * median_seconds(once, repeats=20, warmup=3)


def rows(quick: bool) -> list[BenchRow]:
    torch.set_num_threads(max(1, len(os.sched_getaffinity(0)) - 1))
    steps = 3 if quick else 5
    workers = 2
    rng = np.random.default_rng(0)
    out: list[BenchRow] = []
    with tempfile.TemporaryDirectory(prefix="bench-train-") as tmp:
        root = Path(tmp)
        _write_dataset(root, BATCH * (steps + 2), rng)
        crop = 112
        real_s, mem_s = _paired_step_seconds(root, crop, steps, workers)
        ratio = mem_s / real_s
        out.append(BenchRow("train-loader-overhead", real_s, mem_s, f"s/step (b{BATCH} crop{crop} w{workers})",
                            ratio, f">= {1 / OVERHEAD_LIMIT:.3f}", check(ratio, ">=", 1 / OVERHEAD_LIMIT)))
        out.append(_speed_row(root, 64, 16, steps, workers))
        out.append(_speed_row(root, 224, BATCH, 2 if quick else 3, workers))
    cpu_ms = _infer_ms("cpu")
    # reference: the paper's GPU figure, for scale only (no CPU figure is published)
    out.append(BenchRow("infer-latency-cpu-ms", cpu_ms, PAPER_GPU_MS, "ms (b1 224 rgbd)", None, "paper: GTX 1070"))
    if torch.cuda.is_available():
        gpu_ms = _infer_ms("cuda")
        ratio = PAPER_GPU_MS / gpu_ms
        out.append(BenchRow("infer-latency-gpu-ms", gpu_ms, PAPER_GPU_MS, "ms (b1 224 rgbd)", ratio, ">= 1.0",
                            check(ratio, ">=", 1.0)))
    return out
