"""`relocalize`: Relocalize a raw recording with the CNN and the particle filter.

For each scan/image pair of the bag (paired as ``build-dataset`` pairs them: one sample per scan,
the nearest image within half the scan period): render the range channel, regress the camera pose
and update the filter (Jo et al. 2019, Algorithm 1). Writes the trajectory as TUM; with ``--gt`` (a
pose topic of the bag, or a TUM file of camera poses) also the evaluation folder of ``eval-reloc``.
With ``--map MAPDIR`` (``build-map`` of the training split) the filter also weighs each scan against
the map, the CNN seeds it, and the trajectory is the ICP refinement of its estimate (the estimate
where ICP's gates fail); ``--filter-from`` then also takes the map settings of that evaluation (the
spread of the particles drawn around a CNN pose, matched on a held-out split). With ``--odometry``
the filter predicts each frame with the camera's motion registered from consecutive scans (LiDAR
odometry) instead of constant velocity; with ``--consensus`` as well, the trajectory is the odometry
consensus of the network's poses (``fusionloc.reloc.consensus``) instead of the filter's, and with
``--offline`` the consensus of the poses before and after each frame (a recorded bag, not a live run).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fusionloc.errors import FilterError, UsageError
from fusionloc.tools.cli import add_verbose, positive_float, positive_int, run_main
from fusionloc.tools.filter_cli import add_filter_arguments, filter_config

log = logging.getLogger("relocalize")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="relocalize", description="Relocalize a raw recording with the CNN and "
                                     "the particle filter.")
    parser.add_argument("bag", type=Path, metavar="BAG", help="ROS1 .bag or rosbag2 folder (read-only)")
    parser.add_argument("--run", type=Path, required=True, metavar="RUN", help="run folder written by train-reloc")
    parser.add_argument("--calib", type=Path, required=True, metavar="CALIB.yaml", help="LiDAR-camera calibration")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="TRAJ.tum", help="output trajectory")
    parser.add_argument("--no-pf", action="store_true", help="write the network's poses, no particle filter")
    parser.add_argument("--gt", metavar="TOPIC_OR_TUM", help="ground truth: a pose topic of the bag or a TUM file "
                        "of camera poses; writes the evaluation into --eval-dir")
    parser.add_argument("--eval-dir", type=Path, metavar="DIR", help="evaluation folder (default TRAJ_eval/)")
    parser.add_argument("--gt-tolerance-ms", type=positive_float, default=10.0,
                        help="stamp tolerance against a TUM ground truth (default 10 ms)")
    parser.add_argument("--lidar-topic", help="PointCloud2 topic (auto-detected when unambiguous)")
    parser.add_argument("--camera-info-topic", help="CameraInfo topic (auto-detected when unambiguous)")
    parser.add_argument("--camera-info", type=Path, metavar="FILE",
                        help="intrinsics YAML (ROS camera_info or OpenCV); default: the CameraInfo topic, "
                        "else the calibration's intrinsics (as build-dataset)")
    parser.add_argument("--image-topic", help="Image or CompressedImage topic (auto-detected when unambiguous)")
    parser.add_argument("--sync-tolerance", type=positive_float, metavar="S",
                        help="scan/image pairing tolerance in s (default half the scan period)")
    parser.add_argument("--map", type=Path, metavar="MAPDIR", help="LiDAR map of the training split (build-map): "
                        "weigh each scan against it and refine with ICP")
    add_filter_arguments(parser, from_file=True)
    parser.add_argument("--odometry", action="store_true", help="predict the filter with LiDAR odometry "
                        "(scan-to-scan ICP) instead of constant velocity; needs the bag's PointCloud2 topic")
    parser.add_argument("--consensus", action="store_true", help="with --odometry: write the odometry consensus "
                        "of the network's poses (those of the last 12 s carried to each frame by the odometry, the "
                        "largest set within 2 position sigmas averaged) instead of the filter's estimate")
    parser.add_argument("--offline", action="store_true", help="with --consensus: the consensus also looks at the "
                        "network's poses of the next 24 s (and of the last 24 s): for a recorded bag, not live")
    parser.add_argument("--range-only", action="store_true", help="query the rgbd network on its range channel "
                        "alone (the colour replaced by the training mean); for a season other than the training one")
    parser.add_argument("--gated", action="store_true", help="query the rgbd network on its range channel alone "
                        "for images unlike every training frame's colour statistics, with their colour otherwise "
                        "(needs the run's dataset)")
    parser.add_argument("--test-crops", type=positive_int, default=1, metavar="K",
                        help="query each image with K crops spread across its width and take the median of "
                        "their poses (default 1: the centre crop)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--which", choices=("best", "last", "swa"), default="best",
                        help="checkpoint to load (swa: the weight average of train-reloc --swa-epochs)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    add_verbose(parser)
    return parser


def _ground_truth(args: argparse.Namespace, stamps_ns: Any, calib_path: Path) -> tuple[Any, Any]:
    """(frame indices with ground truth, T_world_cam (M,4,4)) for the relocalized frames."""
    from fusionloc.reloc.metrics import associate

    gt = str(args.gt)
    if Path(gt).is_file():
        from fusionloc.dataset.tum import read_tum

        gt_ns, T_gt = read_tum(gt)
        match = associate(stamps_ns, gt_ns, int(round(args.gt_tolerance_ms * 1e6)), str(args.output), gt)
        return match.index_a, T_gt[match.index_b]
    # a pose topic: the ground truth build-dataset would store for these frames
    from fusionloc.calib.formats import read_calibration
    from fusionloc.dataset.build import plan_bag
    from fusionloc.dataset.options import BuildOptions

    opts = BuildOptions(split="relocalize", lidar_topic=args.lidar_topic, image_topic=args.image_topic,
                        pose_topic=gt, sync_tolerance_ns=None if args.sync_tolerance is None
                        else int(round(args.sync_tolerance * 1e9)))
    plan = plan_bag(args.bag, opts, read_calibration(calib_path), None, None)
    gt_ns = plan.image_stamps_ns[plan.image_index]
    match = associate(stamps_ns, gt_ns, 0, str(args.output), f"{args.bag}: {gt}")
    return match.index_a, plan.T_world_cam[match.index_b]


def run(args: argparse.Namespace) -> int:
    from fusionloc.atomic import refuse_existing
    from fusionloc.calib.formats import read_calibration, read_camera_yaml
    from fusionloc.dataset.bagread import IMAGE_TYPES, POINTCLOUD2, Bag
    from fusionloc.dataset.probe import recording_camera
    from fusionloc.dataset.stream import pair_frames, scan_point_times, stream_frames
    from fusionloc.dataset.tum import write_tum
    from fusionloc.reloc.odometry import OdometryConfig
    from fusionloc.reloc.relocalizer import Relocalizer
    from fusionloc.reloc.track import load_map_stage, relocalize_frames

    for flag, given in (("--map", args.map is not None), ("--odometry", args.odometry)):
        if given and args.no_pf:
            raise UsageError(f"{flag} needs the particle filter (leave out --no-pf)")
    if args.offline and not args.consensus:
        raise UsageError("--offline is a setting of --consensus: give --odometry --consensus --offline")
    if args.consensus and (not args.odometry or args.map is not None):
        raise UsageError("--consensus needs --odometry and replaces the filter's output: give --odometry, "
                         "leave out --map")
    eval_dir = args.eval_dir or args.output.with_name(args.output.stem + "_eval")
    refuse_existing(args.output, *((eval_dir,) if args.gt else ()), overwrite=args.overwrite)
    calib = read_calibration(args.calib)
    camera_file = read_camera_yaml(args.camera_info) if args.camera_info else None
    config = filter_config(args)
    sync_ns = None if args.sync_tolerance is None else int(round(args.sync_tolerance * 1e9))
    with Bag(args.bag) as bag:
        camera, camera_source, _ = recording_camera(bag, args.camera_info_topic, calib, camera_file)
        log.info("intrinsics from the %s", camera_source)
        map_model, icp = (None, None) if args.map is None else load_map_stage(args.map, args.run, args.filter_from)
        reloc = Relocalizer(args.run, dataclasses.replace(calib, camera=camera), config, use_pf=not args.no_pf,
                            device=args.device, which=args.which, rng=args.seed, map_model=map_model, icp=icp,
                            range_only=args.range_only, gated=args.gated, crops=args.test_crops,
                            odometry=OdometryConfig() if args.odometry else None)
        image = bag.resolve_topic(args.image_topic, IMAGE_TYPES, "image")
        lidar = None
        scans_used = args.map is not None or args.odometry
        if reloc.needs_scan or args.lidar_topic or scans_used:
            if POINTCLOUD2 not in bag.topics.values():
                if scans_used:
                    raise FilterError(f"{args.bag}: --map and --odometry need scans but the bag has no PointCloud2 "
                                      "topic")
                raise FilterError(f"{args.bag}: the run {args.run} uses {reloc.channels} input but the bag has no "
                                  "PointCloud2 topic (use an rgb run)")
            lidar = bag.resolve_topic(args.lidar_topic, (POINTCLOUD2,), "lidar")
        scan_index, image_index, stamps_ns = pair_frames(bag, lidar, image, sync_ns)
        if len(stamps_ns) < 2:
            raise FilterError(f"{args.bag}: {len(stamps_ns)} scan/image pair(s) on {image}"
                              f"{' and ' + lidar if lidar else ''}, need at least 2")
        frames = stream_frames(bag, lidar, image, scan_index, image_index)
        times = scan_point_times(args.bag, lidar, scan_index) if scans_used and lidar is not None else None
        track = relocalize_frames(reloc, frames, stamps_ns, times, progress=not args.no_progress)
    n = len(stamps_ns)
    T_out, T_raw, accepted = track.T_world_cam, track.T_world_cam_raw, track.icp_accepted
    agreed = None
    if args.consensus:
        from fusionloc.reloc.consensus import ConsensusConfig, consensus_sequence

        consensus = ConsensusConfig.offline() if args.offline else ConsensusConfig()
        radius_m = consensus.radius_m(config.sigma_p)
        if args.filter_from is None and args.sigma_position is None:
            log.warning("--consensus: poses within %g m (%g position sigmas) agree; set the sigma from held-out "
                        "errors with --filter-from METRICS.yaml of eval-reloc --sigma-from, or --sigma-position",
                        radius_m, consensus.radius_sigmas)
        agreed = consensus_sequence(stamps_ns, T_raw, track.motions, radius_m, consensus)
        T_out = agreed.T_world_cam
    mapped = None
    if map_model is not None and icp is not None:
        from fusionloc.reloc.evaluate import MapRun, map_warning

        mapped = MapRun(track.filtered(track.T_world_cam_filter), T_out, accepted, map_model.config, icp.config,
                        str(args.map))
        warning = map_warning(mapped)
        print(f"ICP accepted on {int(accepted.sum())} of {n} frames (the filter's estimate elsewhere)")
    elif not args.no_pf:
        from fusionloc.reloc.evaluate import filter_warning

        warning = filter_warning(track.filtered(), config)
    if not args.no_pf and warning:
        log.warning("%s", warning)
    source = "network poses" if args.no_pf else "particle filter" if mapped is None else "particle filter + map + ICP"
    if agreed is not None:
        source = "offline odometry consensus" if args.offline else "odometry consensus"
    elif args.odometry:
        source += " with LiDAR odometry"
    write_tum(args.output, stamps_ns, T_out, f"relocalize {args.bag} with {args.run} ({source}), T_world_cam")
    print(f"wrote {args.output}: {n} frames ({reloc.channels}, {source})")
    if args.gt:
        _evaluate(args, eval_dir, stamps_ns, T_raw, None if args.no_pf or mapped is not None else track.filtered(),
                  config, reloc, mapped, agreed)
    return 0


def _evaluate(args: argparse.Namespace, eval_dir: Path, stamps_ns: Any, T_raw: Any, filtered: Any, config: Any,
              reloc: Any, mapped: Any = None, agreed: Any = None) -> None:
    from fusionloc.reloc.eval_io import write_evaluation
    from fusionloc.reloc.evaluate import evaluation_of
    from fusionloc.reloc.particle_filter import FilteredSequence

    index, T_gt = _ground_truth(args, stamps_ns, args.calib)
    if filtered is not None:
        filtered = FilteredSequence(filtered.T_world_cam[index], filtered.covariance[index], filtered.ess[index],
                                    [filtered.events[i] for i in index])
    ev = evaluation_of(stamps_ns[index], T_raw[index], T_gt, filtered, None if filtered is None else config)
    if mapped is not None:
        from fusionloc.reloc.evaluate import MapRun

        f = mapped.filtered
        ev = dataclasses.replace(ev, mapped=MapRun(
            FilteredSequence(f.T_world_cam[index], f.covariance[index], f.ess[index], [f.events[i] for i in index]),
            mapped.T_world_cam_icp[index], mapped.icp_accepted[index], mapped.map_config, mapped.icp_config,
            mapped.map_source))
    if agreed is not None:
        from fusionloc.reloc.consensus import ConsensusSequence

        ev = dataclasses.replace(ev, consensus=ConsensusSequence(agreed.T_world_cam[index], agreed.support[index],
                                                                 agreed.radius_m, agreed.config))
    info = {"source": {"bag": str(args.bag), "run": str(args.run), "gt": str(args.gt), "channels": reloc.channels,
                       "range_only": args.range_only, "gated": args.gated, "test_crops": args.test_crops,
                       "odometry": args.odometry,
                       "consensus": args.consensus, "offline": args.offline,
                       "frames_relocalized": int(len(stamps_ns)),
                       "frames_with_ground_truth": int(len(index))}}
    write_evaluation(eval_dir, ev, train_positions_m=reloc.predictor.train_positions_m, info=info,
                     title=f"{Path(args.bag).name} ({reloc.channels})", overwrite=args.overwrite)
    for section, values in ev.metrics().items():
        print(f"{section:>4}: {values['frames']} frames, translation median {values['translation_median_m']:.3f} m, "
              f"rotation median {values['rotation_median_deg']:.2f} deg")
    print(f"wrote {eval_dir}")


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
