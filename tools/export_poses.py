"""`export-poses`: Export a pose topic of a ROS bag to a TUM trajectory."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from fusionloc.errors import FusionlocError
from fusionloc.tools.cli import add_verbose, run_main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="export-poses", description="Export a pose topic of a ROS bag to a TUM trajectory.")
    add_verbose(parser)
    return parser


def run(args: argparse.Namespace) -> int:
    raise FusionlocError("export-poses is not available in this version")


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
