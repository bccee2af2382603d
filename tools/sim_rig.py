"""`sim-rig`: Simulate a VLP-16 + camera rig and record ROS bags with ground truth.

Sub-commands: ``drive OUT`` (a loop drive through the procedural campus) and ``calib-sweep OUT``
(a static rig facing the 4-hole calibration board at N poses). See ``fusionloc.sim.record``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fusionloc.dataset.rosmsg import BAG_FORMATS
from fusionloc.tools.cli import add_verbose, non_negative_int, positive_float, positive_int, run_main, size_wxh


def sun_direction(text: str) -> tuple[float, float]:
    """argparse type: ``AZ,EL`` in degrees, e.g. ``-130,38`` (the drive's config checks the ranges)."""
    try:
        azimuth, elevation = (float(p) for p in text.split(","))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected AZ,EL in degrees such as -130,38, got {text!r}") from err
    return azimuth, elevation


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", type=Path, help="output folder (bag, truth.yaml, gt.tum, config.yaml)")
    p.add_argument("--format", choices=BAG_FORMATS, default="ros1",
                   help="ros1 .bag, rosbag2 sqlite3 or rosbag2 mcap (default ros1)")
    p.add_argument("--resolution", type=size_wxh, default=(1280, 720), metavar="WxH",
                   help="camera image size (default 1280x720)")
    p.add_argument("--camera-hz", type=positive_float, default=30.0, help="camera rate (default 30)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of trajectory and sensor noise")
    p.add_argument("--world-seed", type=non_negative_int, default=0, help="seed of the procedural world")
    p.add_argument("--extrinsic-seed", type=non_negative_int, default=None,
                   help="draw a random extrinsic within 10 deg / 20 cm of the default rig")
    p.add_argument("--compressed", action="store_true", help="write JPEG /camera/image_raw/compressed")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    add_verbose(p)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sim-rig", description="Simulate a VLP-16 + camera rig and record ROS bags "
                                     "with ground truth.")
    add_verbose(parser)
    sub = parser.add_subparsers(dest="command", required=True, metavar="{drive,calib-sweep}")
    drive = sub.add_parser("drive", help="record a loop drive through the procedural campus")
    _add_common(drive)
    drive.add_argument("--condition", default="train",
                       help="train | test1 (autumn) | test2 (winter) | spring (a season for choosing cross-season "
                            "settings)")
    length = drive.add_mutually_exclusive_group()
    length.add_argument("--frames", type=positive_int, default=100, help="number of LiDAR scans at 10 Hz")
    length.add_argument("--loops", type=positive_float, default=0.0,
                        help="drive this many loops of the avenue instead (both lanes, the U-turns)")
    drive.add_argument("--images", type=positive_int, default=0,
                       help="spread this many camera images over the drive (sets the camera rate instead of "
                            "--camera-hz)")
    drive.add_argument("--pedestrians", type=non_negative_int, default=None,
                       help="pedestrians on the sidewalks (default: the condition's)")
    drive.add_argument("--sun", type=sun_direction, default=None, metavar="AZ,EL",
                       help="sun azimuth (from the avenue's +x towards +y) and elevation in degrees: the "
                            "condition's season at another hour (default: the condition's sun)")
    sweep = sub.add_parser("calib-sweep", help="record a static rig facing the calibration board")
    _add_common(sweep)
    sweep.add_argument("--poses", type=positive_int, default=8, help="board poses, each held about 1 s")
    sweep.add_argument("--target", type=Path, default=None, help="target board YAML (default: the toolkit's board)")
    sweep.add_argument("--condition", default="train", help="train | test1 | test2 | spring (light of the scene)")
    return parser


def run(args: argparse.Namespace) -> int:
    from fusionloc.calib.formats import read_target
    from fusionloc.sim.record import DriveConfig, SweepConfig, record_calib_sweep, record_drive

    common = {"seed": args.seed, "world_seed": args.world_seed, "format": args.format,
              "resolution": tuple(args.resolution), "camera_hz": args.camera_hz,
              "extrinsic_seed": args.extrinsic_seed, "compressed": args.compressed, "condition": args.condition}
    if args.command == "drive":
        config = DriveConfig(frames=args.frames, loops=args.loops, images=args.images, pedestrians=args.pedestrians,
                             sun_deg=args.sun, **common)
        summary = record_drive(args.out, config, overwrite=args.overwrite)
    else:
        target: dict[str, Any] = {} if args.target is None else {"target": read_target(args.target).to_dict()}
        summary = record_calib_sweep(args.out, SweepConfig(poses=args.poses, **target, **common),
                                     overwrite=args.overwrite)
    counts = ", ".join(f"{topic} {n}" for topic, n in sorted(summary.counts.items()))
    print(f"{summary.bag}: {summary.duration_s:.1f} s; {counts}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
