"""The particle filter's command-line options, shared by ``eval-reloc`` and ``relocalize``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from fusionloc.tools.cli import positive_float, positive_int


def add_filter_arguments(parser: argparse.ArgumentParser, *, from_file: bool = False) -> None:
    """--particles, --sigma, --sigma-position, --sigma-orientation, --position-noise, --resample, --seed and,
    with ``from_file``, --filter-from."""
    if from_file:
        parser.add_argument("--filter-from", type=Path, metavar="METRICS.yaml",
                            help="the filter settings of an earlier evaluation (its metrics.yaml, e.g. from "
                            "eval-reloc --sigma-from val); replaces the filter options below")
    parser.add_argument("--particles", type=positive_int, default=1000, help="particles (default 1000)")
    parser.add_argument("--sigma", type=positive_float, default=0.1,
                        help="measurement sigma of the filter (paper: 0.1)")
    parser.add_argument("--sigma-position", type=positive_float, metavar="M",
                        help="position sigma in m (default --sigma)")
    parser.add_argument("--sigma-orientation", type=positive_float, metavar="S",
                        help="quaternion-distance sigma (default --sigma)")
    parser.add_argument("--position-noise", type=float, default=0.0, metavar="M",
                        help="random walk of the position in m per sqrt(s) (default 0; eval-reloc --sigma-from "
                        "sets it to the position sigma)")
    parser.add_argument("--resample", choices=("always", "ess"), default="always",
                        help="resample every step (paper) or when ESS < N/2")
    parser.add_argument("--seed", type=int, default=0, help="filter random seed (default 0)")


def filter_config(args: argparse.Namespace) -> Any:
    """The FilterConfig of the options :func:`add_filter_arguments` added."""
    from fusionloc.reloc.particle_filter import FilterConfig

    if getattr(args, "filter_from", None) is not None:
        from fusionloc.reloc.eval_io import read_filter_config

        return read_filter_config(args.filter_from)

    return FilterConfig(particles=args.particles, sigma=args.sigma, sigma_position_m=args.sigma_position,
                        sigma_orientation=args.sigma_orientation, resample=args.resample,
                        position_noise_m=args.position_noise)
