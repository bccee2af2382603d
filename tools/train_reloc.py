"""`train-reloc`: Train a 3- or 4-channel GoogLeNet PoseNet on a built dataset."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from fusionloc.errors import FusionlocError
from fusionloc.tools.cli import add_verbose, run_main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="train-reloc", description="Train a 3- or 4-channel GoogLeNet PoseNet on a built dataset.")
    add_verbose(parser)
    return parser


def run(args: argparse.Namespace) -> int:
    raise FusionlocError("train-reloc is not available in this version")


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
