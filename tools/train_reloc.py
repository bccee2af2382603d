"""`train-reloc`: Train a 3- or 4-channel GoogLeNet PoseNet on a built dataset.

Settings come from the defaults, then ``--config FILE`` (or RUN/config.yaml with ``--resume``),
then the flags given on the command line. Under ``torchrun`` every process runs this program
and rank 0 writes the run folder.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fusionloc.tools.cli import add_verbose, non_negative_int, positive_float, positive_int, run_main, size_wxh

# flag destination -> TrainConfig field
FIELD_OF = {"dataset": "dataset", "output": "run_dir", "channels": "channels", "epochs": "epochs",
            "batch_size": "batch_size", "lr": "lr", "beta": "beta", "learn_weights": "learn_weights",
            "resize": "resize", "crop": "crop", "pretrained": "pretrained", "seed": "seed", "device": "device",
            "amp": "amp", "workers": "workers", "val_split": "val_split", "train_split": "train_split",
            "train_frames": "train_frames",
            "freeze_bn": "freeze_bn", "threads": "threads", "progress": "progress", "weight_decay": "weight_decay",
            "lr_schedule": "lr_schedule", "color_jitter": "color_jitter", "rgb_dropout": "rgb_dropout",
            "shadows": "shadows", "swa_epochs": "swa_epochs", "channels_last": "channels_last",
            "range_encoding": "range_encoding", "random_erasing": "random_erasing",
            "colour_encoding": "colour_encoding"}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="train-reloc", description="Train a 3- or 4-channel GoogLeNet PoseNet "
                                     "on a built dataset.", argument_default=argparse.SUPPRESS)
    parser.add_argument("dataset", nargs="?", metavar="DATASET", help="dataset folder written by build-dataset")
    parser.add_argument("-o", "--output", metavar="RUN", help="run folder (config, metrics, checkpoints)")
    parser.add_argument("--channels", choices=("rgb", "rgbd"), help="input channels (default rgbd)")
    parser.add_argument("--epochs", type=positive_int, help="total epochs (default 30)")
    parser.add_argument("--batch-size", type=positive_int, help="global batch size (default 32)")
    parser.add_argument("--lr", type=positive_float, help="Adam learning rate (default 1e-4)")
    parser.add_argument("--lr-schedule", choices=("constant", "cosine"),
                        help="constant (default) or cosine annealing to 1%% of --lr at the last epoch")
    parser.add_argument("--weight-decay", type=float, help="Adam weight decay (default 0)")
    parser.add_argument("--beta", type=positive_float, help="quaternion loss weight (default 500)")
    parser.add_argument("--learn-weights", action="store_true", help="learned loss weights (Kendall 2017)")
    parser.add_argument("--resize", type=size_wxh, metavar="WxH", help="image size before cropping (455x256)")
    parser.add_argument("--crop", type=positive_int, metavar="N", help="square crop in px, >= 64 (default 224)")
    parser.add_argument("--pretrained", metavar="FILE", help="torchvision-format GoogLeNet state dict")
    parser.add_argument("--seed", type=int, help="random seed (default 0)")
    parser.add_argument("--device", choices=("cpu", "cuda"), help="default cpu")
    parser.add_argument("--amp", action="store_true", help="mixed precision (fp16 on CUDA, bf16 on CPU)")
    parser.add_argument("--no-channels-last", dest="channels_last", action="store_false",
                        help="keep tensors in PyTorch's default layout (channels-last trains faster on CPUs)")
    parser.add_argument("--workers", type=non_negative_int, help="data loader processes (default 2)")
    parser.add_argument("--threads", type=non_negative_int, help="torch threads per process (0 = auto)")
    parser.add_argument("--train-split", metavar="NAME", help="training split (default train)")
    parser.add_argument("--train-frames", type=non_negative_int, metavar="N",
                        help="train on N frames spread evenly over the training split (default 0 = all)")
    parser.add_argument("--val-split", metavar="NAME", help="validation split for checkpoint_best.pt")
    parser.add_argument("--color-jitter", type=float, metavar="S",
                        help="random colour map of strength S in [0, 1] (light, season; default 0)")
    parser.add_argument("--shadows", type=float, metavar="P",
                        help="darken or brighten random polygons of a sample's RGB with probability P (default 0)")
    parser.add_argument("--rgb-dropout", type=float, metavar="P",
                        help="rgbd: train a sample on range alone with probability P (default 0)")
    parser.add_argument("--random-erasing", type=float, metavar="P",
                        help="with probability P replace one random rectangle of a sample by the mean colour and "
                             "no range return (random erasing; default 0)")
    parser.add_argument("--range-encoding", choices=("metres", "metres-filled", "inverse", "inverse-filled"),
                        help="rgbd: the range channel in metres (default) or as inverse range (1/m, no return = 0); "
                             "-filled: with the rows between the LiDAR's rings filled")
    parser.add_argument("--colour-encoding", choices=("rgb", "gradient", "invariant"),
                        help="the colour channels as RGB (default), or as an image's gradient divided by its "
                             "local mean magnitude (g_x, g_y, |g|): of the grey image (gradient), or of the "
                             "illumination-invariant image log G - a log B - (1-a) log R (invariant), in which "
                             "shadows and the sun's side leave no mark")
    parser.add_argument("--swa-epochs", type=non_negative_int, metavar="N",
                        help="also write checkpoint_swa.pt, the mean of the weights after each of the last N "
                             "epochs (stochastic weight averaging; default 0 = off)")
    parser.add_argument("--freeze-bn", action="store_true", help="batch norm uses running statistics")
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    parser.add_argument("--config", type=Path, metavar="FILE", help="YAML config (e.g. an earlier RUN/config.yaml)")
    parser.add_argument("--resume", action="store_true", help="continue RUN from checkpoint_last.pt")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing run in RUN")
    add_verbose(parser)
    return parser


def resolve_config(args: argparse.Namespace) -> Any:
    """TrainConfig from defaults, the config file, and the flags given."""
    from fusionloc.errors import TrainingError
    from fusionloc.reloc.run_config import CONFIG_FILE, TrainConfig, read_config

    given = vars(args)
    config_path = given.get("config")
    if config_path is None and given.get("resume"):
        if "output" not in given:
            raise TrainingError("--resume needs -o RUN")
        config_path = Path(given["output"]) / CONFIG_FILE
    data = read_config(config_path) if config_path is not None else {}
    cfg = TrainConfig.from_dict(data, str(config_path) if config_path else "defaults")
    for dest, name in FIELD_OF.items():
        if dest in given:
            value = given[dest]
            if name == "resize":
                value = list(value)
            elif name == "dataset":     # absolute, so the run's config.yaml works from any folder
                value = str(Path(value).absolute())
            setattr(cfg, name, value)
    return cfg


def run(args: argparse.Namespace) -> int:
    from fusionloc.dataset.layout import check_dataset_folder
    from fusionloc.reloc.train import train

    cfg = resolve_config(args)
    check_dataset_folder(cfg.validate().dataset)
    result = train(cfg, resume=getattr(args, "resume", False), overwrite=getattr(args, "overwrite", False))
    if result.metrics and os.environ.get("RANK", "0") == "0":
        last = result.metrics[-1]
        print(f"{result.run_dir}: {result.epochs_done} epochs, last loss {last['loss']:.4f}, "
              f"best epoch {result.best_epoch}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
