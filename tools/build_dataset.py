"""`build-dataset`: Turn ROS bags into RGB + range datasets with ground-truth camera poses."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from fusionloc.errors import FusionlocError
from fusionloc.tools.cli import add_verbose, run_main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="build-dataset", description="Turn ROS bags into RGB + range datasets with ground-truth camera poses.")
    add_verbose(parser)
    return parser


def run(args: argparse.Namespace) -> int:
    raise FusionlocError("build-dataset is not available in this version")


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
