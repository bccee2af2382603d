"""Two-process DDP (gloo, CPU) under torchrun gives the one-process result up to float tolerance.

Batch norm uses running statistics and dropout is off, so that per-process batch statistics and
dropout masks do not differ between the two set-ups; what remains is the split of every global
batch over the processes and DDP's gradient averaging.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import torch
from train_fixtures import write_tiny_dataset

from fusionloc.reloc.checkpoint import load_checkpoint
from fusionloc.reloc.run_config import TrainConfig
from fusionloc.reloc.train import train


def test_two_process_gloo_matches_one_process(tmp_path: Path) -> None:
    dataset = write_tiny_dataset(tmp_path / "data", {"train": 8}, size_wh=(80, 64))
    cfg = TrainConfig(dataset=str(dataset), run_dir=str(tmp_path / "single"), channels="rgb", resize=[80, 64],
                      crop=64, batch_size=4, epochs=1, workers=0, threads=1, progress=False, freeze_bn=True,
                      dropout=0.0, dropout_aux=0.0, lr=1e-3)
    train(cfg)
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "fusionloc.tools.train_reloc", str(dataset), "-o", str(tmp_path / "ddp"), "--channels", "rgb",
           "--resize", "80x64", "--crop", "64", "--batch-size", "4", "--epochs", "1", "--workers", "0",
           "--threads", "1", "--no-progress", "--freeze-bn", "--lr", "1e-3"]
    config = tmp_path / "ddp.yaml"
    config.write_text("dropout: 0.0\ndropout_aux: 0.0\n")
    proc = subprocess.run([*cmd, "--config", str(config)], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    single = load_checkpoint(tmp_path / "single" / "checkpoint_last.pt")
    ddp = load_checkpoint(tmp_path / "ddp" / "checkpoint_last.pt")
    assert ddp["config"] == replace(cfg, run_dir=str(tmp_path / "ddp")).to_dict()
    assert [float(s["step"]) for s in ddp["optimizer"]["state"].values()][:1] == [2.0]  # two global batches
    # Adam's step is ~lr * g/|g|: rounding differences in near-zero gradients reach a few 1e-5 on
    # single elements, so the bound is a tenth of one step (lr 1e-3), while most elements agree to 1e-6.
    for key, value in single["model"].items():
        if value.is_floating_point():
            torch.testing.assert_close(ddp["model"][key], value, rtol=0.0, atol=1e-4, msg=key)
            assert (ddp["model"][key] - value).abs().median() < 1e-6, key
    assert abs(single["metrics"][0]["loss"] - ddp["metrics"][0]["loss"]) < 1e-4 * single["metrics"][0]["loss"]
