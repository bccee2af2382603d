"""`calib-lidar-cam`: Estimate the LiDAR-camera extrinsic (Velas target + edge alignment, or targetless)."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from fusionloc.atomic import refuse_existing
from fusionloc.errors import InputError, UsageError
from fusionloc.tools.cli import add_verbose, non_negative_int, positive_float, positive_int, run_main

if TYPE_CHECKING:
    from fusionloc.calib.pipeline import CalibConfig

log = logging.getLogger("calib-lidar-cam")
EXPORT_SUFFIX = {"kitti": ".kitti_velo_to_cam.txt", "ros-tf": ".ros_static_tf.txt", "urdf": ".urdf.xml"}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="calib-lidar-cam",
        description="Estimate the LiDAR-camera extrinsic (Velas target + edge alignment, or targetless).")
    parser.add_argument("input", type=Path,
                        help="ROS1 .bag, rosbag2 folder, or KITTI folder (velodyne/, image_2/, calib/ with "
                        "object <frame>.txt or raw calib_velo_to_cam.txt + calib_cam_to_cam.txt)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="calibration YAML to write")
    parser.add_argument("--lidar-topic", help="PointCloud2 topic (default: the only one)")
    parser.add_argument("--image-topic", help="Image or CompressedImage topic (default: the only one)")
    parser.add_argument("--camera-info-topic", help="CameraInfo topic (default: the only one)")
    parser.add_argument("--camera-info", type=Path, help="intrinsics file (ROS camera_info or OpenCV YAML)")
    parser.add_argument("--target", type=Path, help="board geometry YAML (default: the toolkit's board)")
    parser.add_argument("--targetless", action="store_true", help="skip the target stage; refine --init")
    parser.add_argument("--init", type=Path,
                        help="initial calibration: our YAML, a KITTI object calib txt, or KITTI raw "
                        "calib_velo_to_cam.txt (calib_cam_to_cam.txt beside it)")
    parser.add_argument("--export", choices=sorted(EXPORT_SUFFIX), action="append", default=[],
                        help="also write this format beside the output (repeatable)")
    parser.add_argument("--overlay", type=Path, help="folder for overlay PNGs")
    parser.add_argument("--search-deg", type=positive_float, default=None,
                        help="fine search half-width, degrees (default 2 targetless, 0.5 after the target stage)")
    parser.add_argument("--search-cm", type=positive_float, default=None,
                        help="fine search half-width, cm (default 10 targetless, 2 after the target stage)")
    parser.add_argument("--bootstrap", type=positive_int, default=None,
                        help="also re-search this many frame resamples; the larger sigma is reported")
    parser.add_argument("--restarts", type=non_negative_int, default=None,
                        help="targetless: searches from this many random points of the box and as many around "
                        "the first optimum, to leave lower optima (default 5; 0 is faster)")
    parser.add_argument("--gamma", type=positive_float, default=None, help="IDT decay per pixel (default 0.98)")
    parser.add_argument("--no-intensity-edges", action="store_true",
                        help="score the LiDAR's depth steps only, not its intensity steps (road paint)")
    parser.add_argument("--board-outline", action="store_true",
                        help="target mode: score the board's outline at its fitted pose instead of its ring edges")
    parser.add_argument("--pose-topic", help="targetless on a moving rig: the pose topic (Odometry, PoseStamped, "
                        "...) with which each scan is moved to its image's time (default: the bag's only one)")
    parser.add_argument("--no-deskew", action="store_true",
                        help="targetless: use the scans as recorded, not moved to their images' times")
    parser.add_argument("--max-frames", type=positive_int, default=None, help="read at most this many scans")
    parser.add_argument("--kitti-frames", type=_frame_range, default=None, metavar="FIRST:LAST",
                        help="KITTI folders: use the frames with these indices (inclusive), e.g. 1:5")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_verbose(parser)
    return parser


def _frame_range(text: str) -> tuple[int, int]:
    try:
        first, last = (int(v) for v in text.split(":"))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected FIRST:LAST such as 1:5, got {text!r}") from err
    if first < 0 or last < first:
        raise argparse.ArgumentTypeError(f"expected 0 <= FIRST <= LAST, got {text!r}")
    return first, last


def _outputs(args: argparse.Namespace) -> list[Path]:
    out = [args.output] + [args.output.with_name(args.output.stem + EXPORT_SUFFIX[e]) for e in args.export]
    return out + ([args.overlay] if args.overlay else [])


def _config(args: argparse.Namespace) -> CalibConfig:
    """The solver's configuration: the defaults with the flags given."""
    from fusionloc.calib import formats
    from fusionloc.calib.fine import FineConfig
    from fusionloc.calib.pipeline import CalibConfig

    config = CalibConfig()
    if args.target:
        config = replace(config, target=formats.read_target(args.target))
    fine = config.fine
    if args.search_deg:
        fine = replace(fine, search_deg=args.search_deg)
        config = replace(config, target_search_deg=args.search_deg)
    if args.search_cm:
        fine = replace(fine, search_cm=args.search_cm)
        config = replace(config, target_search_cm=args.search_cm)
    if args.bootstrap:
        fine = replace(fine, bootstrap=args.bootstrap)
    if args.restarts is not None:
        fine = replace(fine, restarts=args.restarts, near_restarts=args.restarts)
    config = replace(config, fine=FineConfig(**vars(fine)))
    if args.gamma:
        config = replace(config, edge_gamma=args.gamma)
    if args.board_outline:
        config = replace(config, board_model_edges=True)
    if args.no_intensity_edges:
        config = replace(config, intensity_edge_weight=0.0)
    return config


def run(args: argparse.Namespace) -> int:
    import yaml

    from fusionloc.atomic import write_text_atomic
    from fusionloc.calib import formats
    from fusionloc.calib.overlay import write_overlays
    from fusionloc.calib.pipeline import calibrate
    from fusionloc.calib.run_record import calibration_from_run
    from fusionloc.dataset.recording import InputOptions, load_recording

    refuse_existing(*_outputs(args), overwrite=args.overwrite)
    if args.targetless and args.init is None and not (args.input / "calib").is_dir():
        raise InputError("--targetless needs --init FILE (or a KITTI folder with calib/*.txt)")
    if (args.pose_topic or args.no_deskew) and not args.targetless:
        raise UsageError("--pose-topic and --no-deskew go with --targetless (a target sweep is recorded still)")
    config = _config(args)
    options = InputOptions(args.lidar_topic, args.image_topic, args.camera_info_topic, args.camera_info,
                           args.max_frames, args.kitti_frames,
                           move_to_images=args.targetless and not args.no_deskew, pose_topic=args.pose_topic)
    progress = not args.no_progress
    recording = load_recording(args.input, options, progress=progress)
    T_init = None
    if args.init is not None:
        T_init = formats.read_calibration(args.init, recording.camera.size).T_cam_lidar
    result = calibrate(recording, config, targetless=args.targetless, T_init=T_init, progress=progress)
    calib = calibration_from_run(result, config, recording.camera,
                                 [str(args.input)] + ([str(args.init)] if args.init else []),
                                 targetless=args.targetless, motion=recording.notes.get("motion", ""))
    unc = result.fine.uncertainty
    text = yaml.safe_dump(formats.calibration_to_dict(calib), sort_keys=False, default_flow_style=None)
    if args.overlay:
        write_overlays(args.overlay, recording, result, config, overwrite=args.overwrite)
    exporters = {"kitti": formats.format_kitti_velo_to_cam, "ros-tf": formats.format_ros_static_tf,
                 "urdf": formats.format_urdf_joint}
    for kind in args.export:
        write_text_atomic(args.output.with_name(args.output.stem + EXPORT_SUFFIX[kind]), exporters[kind](calib))
    write_text_atomic(args.output, text)
    t = result.T_cam_lidar[:3, 3]
    log.info("wrote %s: t = [%.4f %.4f %.4f] m, score %.4g, uncertainty (1 sigma) %s", args.output, *t,
             result.fine.score, ", ".join(f"{k} {v:.3g}" for k, v in unc.items()))
    if result.poorly_observed:
        log.warning("poorly observed axes: %s: these are not trustworthy (see poorly_observed_axes in %s)",
                    ", ".join(f"{a} (1 sigma {unc[a]:.3g})" for a in result.poorly_observed), args.output)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
