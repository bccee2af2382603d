"""`build-map`: Build the LiDAR map of a dataset split for the particle filter (eval-reloc/relocalize --map).

The split's scans are read again from its source bags (as ``build-dataset`` paired them), moved
into the world frame through the split's ground-truth poses and voxel-downsampled. OUT receives
``map.ply`` (points with normals; Open3D, CloudCompare), ``map.yaml`` (frame, voxel size, split,
source bags) and the precomputed distance fields of the filter's default settings.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from fusionloc.tools.cli import add_verbose, positive_float, positive_int, run_main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="build-map", description="Build the LiDAR map of a dataset split for "
                                     "the particle filter (eval-reloc/relocalize --map).")
    parser.add_argument("dataset", type=Path, metavar="DATASET", help="dataset folder written by build-dataset")
    parser.add_argument("--split", default="train", help="split to map (default train; never a test split)")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="MAPDIR", help="output folder")
    parser.add_argument("--voxel", type=positive_float, default=0.1, metavar="M", help="voxel size (default 0.1 m)")
    parser.add_argument("--min-passes", type=positive_int, default=1, metavar="K",
                        help="keep voxels seen on at least K passes (default 1: all)")
    parser.add_argument("--pass-gap", type=positive_float, default=20.0, metavar="S",
                        help="observations of a voxel further apart than this are separate passes (default 20 s)")
    parser.add_argument("--max-range", type=positive_float, default=60.0, metavar="M",
                        help="points farther from the LiDAR are left out (default 60 m)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    add_verbose(parser)
    return parser


def run(args: argparse.Namespace) -> int:
    from fusionloc.atomic import refuse_existing
    from fusionloc.reloc.lidar_map import MapOptions, build_split_map, write_map
    from fusionloc.reloc.map_likelihood import MapModel

    refuse_existing(args.output, overwrite=args.overwrite)
    options = MapOptions(voxel_m=args.voxel, min_passes=args.min_passes, pass_gap_s=args.pass_gap,
                         max_range_m=args.max_range)
    lidar_map = build_split_map(args.dataset, args.split, options, progress=not args.no_progress)
    write_map(args.output, lidar_map, overwrite=args.overwrite, fields=MapModel(lidar_map.points_world))
    info = lidar_map.info
    print(f"wrote {args.output}: {info['points']} points from {info['frames']} scans of split {args.split!r} "
          f"in frame {info['frame']!r} ({args.voxel:g} m voxels, {info['dropped_by_passes']} voxels dropped "
          f"as seen on fewer than {args.min_passes} passes)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
