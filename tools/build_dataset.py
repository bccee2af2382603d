"""`build-dataset`: Turn ROS bags into RGB + range datasets with ground-truth camera poses."""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence

from fusionloc.errors import FusionlocError
from fusionloc.tools.cli import add_verbose, non_negative_int, positive_float, positive_int, run_main, size_wxh


def default_workers() -> int:
    """Render processes by default: CPUs - 2, at most 4 (0 on 2 cores: render threads in this process)."""
    return max(0, min(4, len(os.sched_getaffinity(0)) - 2))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="build-dataset",
        description="Turn ROS bags (ROS1 .bag, rosbag2 sqlite3 or mcap folders) into an RGB + range dataset "
                    "with the camera pose of every frame; or print a dataset's summary (--summary OUT).")
    parser.add_argument("bags", nargs="*", metavar="BAG", help="input bags (read-only)")
    parser.add_argument("-o", "--out", metavar="OUT", help="dataset folder")
    parser.add_argument("--split", metavar="NAME", help="split to build, e.g. train, test1")
    parser.add_argument("--calib", metavar="CALIB.yaml", help="LiDAR-camera calibration (project YAML)")
    parser.add_argument("--summary", metavar="OUT", help="print Table 1 (frames and extent per split) and exit")
    topics = parser.add_argument_group("topics (auto-detected by type when unambiguous)")
    topics.add_argument("--lidar-topic", help="sensor_msgs/PointCloud2 topic")
    topics.add_argument("--image-topic", help="sensor_msgs/Image or CompressedImage topic")
    topics.add_argument("--camera-info-topic", help="sensor_msgs/CameraInfo topic")
    topics.add_argument("--camera-info", metavar="FILE",
                        help="intrinsics YAML (ROS camera_info or OpenCV); default: the CameraInfo topic, "
                             "else the calibration's intrinsics")
    poses = parser.add_argument_group("pose source (one of; default: the bag's only Odometry, PoseStamped, "
                                      "PoseWithCovarianceStamped or TransformStamped topic)")
    poses.add_argument("--pose-topic", help="Odometry, PoseStamped, PoseWithCovarianceStamped, TransformStamped "
                                            "or tf topic")
    poses.add_argument("--pose-parent", help="tf parent (world) frame, with a tf --pose-topic")
    poses.add_argument("--pose-child", help="tf child (body) frame, with a tf --pose-topic")
    poses.add_argument("--poses", metavar="FILE.tum", help="TUM trajectory of the body frame in the world")
    poses.add_argument("--pose-frame", help="frame the poses give when the source does not say "
                                            "(TUM, PoseStamped); default: the LiDAR frame")
    sampling = parser.add_argument_group("sampling")
    sampling.add_argument("--sample-on", choices=("lidar", "camera"), default="lidar",
                          help="one sample per scan (default) or per image")
    sampling.add_argument("--sync-tolerance", type=positive_float, metavar="S",
                          help="max scan-image stamp difference in seconds (default: half the scan period)")
    sampling.add_argument("--pose-tolerance", type=positive_float, default=0.05, metavar="S",
                          help="max distance outside the pose track in seconds (default 0.05)")
    sampling.add_argument("--max-pose-gap", type=positive_float, default=0.5, metavar="S",
                          help="no interpolation across pose gaps longer than this (default 0.5 s)")
    out = parser.add_argument_group("output")
    out.add_argument("--size", type=size_wxh, default=(455, 256), metavar="WxH", help="stored size (default 455x256)")
    out.add_argument("--full-resolution", action="store_true", help="store the camera's full resolution")
    out.add_argument("--range-mode", choices=("euclidean", "z"), default="euclidean",
                     help="range = Euclidean distance (default) or z depth")
    out.add_argument("--deskew", action="store_true", help="move points to the image time (per-point time field)")
    out.add_argument("--densify", action="store_true", help="also write range_dense/ (5x5 nearest-return fill)")
    out.add_argument("--png-compression", type=int, choices=range(10), default=1, metavar="0-9",
                     help="PNG compression level (default 1)")
    out.add_argument("--skip-bad-messages", action="store_true",
                     help="skip malformed scans, images and poses (counted in the summary and dataset.yaml) "
                          "instead of failing")
    out.add_argument("--max-bad-messages", type=positive_int, default=10, metavar="N",
                     help="with --skip-bad-messages, fail when a bag has more than N malformed messages (default 10)")
    out.add_argument("--overwrite", action="store_true", help="rebuild an existing split")
    out.add_argument("--resume", action="store_true", help="continue an interrupted build of this split")
    out.add_argument("--workers", type=non_negative_int, default=default_workers(),
                     help="render processes beside the one reading the bags; 0 renders in threads of that "
                          "process, one per CPU (default: CPUs - 2, at most 4; 0 on 2 cores)")
    out.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_verbose(parser)
    return parser


def _build(args: argparse.Namespace) -> int:
    from fusionloc.calib.formats import read_calibration, read_camera_yaml
    from fusionloc.dataset.build import build_split
    from fusionloc.dataset.options import BuildOptions
    from fusionloc.dataset.poses import PoseTrack
    from fusionloc.dataset.tum import read_tum

    missing = [flag for flag, value in (("BAG", args.bags), ("-o/--out", args.out), ("--split", args.split),
                                        ("--calib", args.calib)) if not value]
    if missing:
        raise FusionlocError(f"missing {', '.join(missing)} (or use --summary OUT)")
    if args.pose_topic and args.poses:
        raise FusionlocError("give one pose source: --pose-topic TOPIC or --poses FILE.tum, not both")
    calib = read_calibration(args.calib)
    camera = read_camera_yaml(args.camera_info) if args.camera_info else None
    track = None
    if args.poses:
        stamps, T = read_tum(args.poses)
        track = PoseTrack.from_unsorted(stamps, T, "world", args.pose_frame or "", args.poses)
    opts = BuildOptions(
        split=args.split, size_wh=None if args.full_resolution else tuple(args.size),
        lidar_topic=args.lidar_topic, image_topic=args.image_topic, camera_info_topic=args.camera_info_topic,
        pose_topic=args.pose_topic, pose_parent=args.pose_parent, pose_child=args.pose_child,
        poses_tum=args.poses, pose_frame=args.pose_frame, sample_on=args.sample_on,
        sync_tolerance_ns=None if args.sync_tolerance is None else round(args.sync_tolerance * 1e9),
        pose_tolerance_ns=round(args.pose_tolerance * 1e9), max_pose_gap_ns=round(args.max_pose_gap * 1e9),
        range_mode=args.range_mode, deskew=args.deskew, densify=args.densify,
        png_compression=args.png_compression, workers=args.workers,
        max_bad_messages=args.max_bad_messages if args.skip_bad_messages else 0)
    result = build_split(args.bags, args.out, opts, calib, calibration_source=args.calib, camera_file=camera,
                         tum_track=track, overwrite=args.overwrite, resume=args.resume,
                         progress=not args.no_progress)
    skips = ", ".join(f"{k} {v}" for k, v in sorted(result.skipped.items())) or "none"
    print(f"{result.folder}: {result.frames} frames, extent {result.extent_m[0]:.1f} m x "
          f"{result.extent_m[1]:.1f} m; skipped: {skips}")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.summary:
        from fusionloc.dataset.summary import format_summary

        print(format_summary(args.summary), end="")
        return 0
    return _build(args)


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
