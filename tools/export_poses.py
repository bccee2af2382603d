"""`export-poses`: Export a pose topic of a ROS bag to a TUM trajectory."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from fusionloc.tools.cli import add_verbose, run_main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="export-poses",
        description="Export a pose topic of a ROS bag (nav_msgs/Odometry, geometry_msgs/PoseStamped, "
                    "PoseWithCovarianceStamped, TransformStamped, or tf with --parent/--child) to a TUM "
                    "trajectory at header stamps, for evo and other tools.")
    parser.add_argument("bag", metavar="BAG", help="ROS1 .bag, or rosbag2 folder (sqlite3 or mcap)")
    parser.add_argument("--topic", required=True, help="pose topic")
    parser.add_argument("--parent", help="tf parent frame (for a tf topic)")
    parser.add_argument("--child", help="tf child frame (for a tf topic)")
    parser.add_argument("-o", "--out", required=True, type=Path, metavar="FILE.tum", help="output TUM file")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output")
    add_verbose(parser)
    return parser


def run(args: argparse.Namespace) -> int:
    from fusionloc.atomic import refuse_existing
    from fusionloc.dataset.bagread import Bag
    from fusionloc.dataset.poses import read_pose_track
    from fusionloc.dataset.tum import write_tum

    refuse_existing(args.out, overwrite=args.overwrite)
    with Bag(args.bag) as bag:
        track = read_pose_track(bag, args.topic, args.parent, args.child)
    frames = f"{track.parent or '?'} -> {track.child or '?'}"
    write_tum(args.out, track.stamps_ns, track.T_parent_child,
              comment=f"export-poses {args.bag} {args.topic} ({frames}), header stamps")
    print(f"{args.out}: {len(track)} poses of {frames} from {args.topic}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
