"""`eval-reloc`: Evaluate a trained PoseNet (with the particle filter) and write Table 2.

Three modes::

    eval-reloc RUN --split NAME [--dataset DIR] [--pf] -o OUT      a trained run on a dataset split
    eval-reloc --pred PRED.tum --gt GT.tum [--pf] -o OUT           any pose sequence (TUM files)
    eval-reloc --table RUN_RGB RUN_RGBD --splits S1 S2 -o OUT      Table 2 of Jo et al. 2019

OUT receives pred.tum, pf.tum (with --pf), gt.tum, errors.csv, metrics.yaml, trajectory.png and
error_cdf.png; the table mode writes OUT/table2.md and one such folder per run, split and filter.
With ``--map MAPDIR`` (a map of the training split from ``build-map``; RUN or --table) the rgbd
network also runs through the filter with the map and ICP: map.tum and icp.tum, and Table 2's rows
"Proposed + map" and "+ ICP" beside the paper's rows. Each frame's scan is read from the split's
source bags (dataset.yaml), paired as build-dataset paired it. With ``--range-only`` the rgbd network
sees its range channel alone, the colour replaced by the training mean as RGB dropout does in
training (RUN: every output; --table: the rows "PoseNet+Depth, range only" and "Proposed, range
only" beside the others, in the folders SPLIT_rgbd-range).
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from fusionloc.errors import FilterError, UsageError
from fusionloc.tools.cli import add_verbose, positive_float, positive_int, run_main
from fusionloc.tools.filter_cli import add_filter_arguments, filter_config

log = logging.getLogger("eval-reloc")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="eval-reloc", description="Evaluate a trained PoseNet (with the particle "
                                     "filter) and write Table 2.")
    parser.add_argument("run", nargs="?", metavar="RUN", help="run folder written by train-reloc")
    parser.add_argument("--split", metavar="NAME", help="dataset split to evaluate (with RUN)")
    parser.add_argument("--dataset", type=Path, metavar="DIR", help="dataset folder (default: the run's own)")
    parser.add_argument("--pred", type=Path, metavar="PRED.tum", help="regressed poses (TUM) of any regressor; "
                        "quaternions are normalised on reading, zero ones are an error")
    parser.add_argument("--gt", type=Path, metavar="GT.tum", help="ground-truth poses (TUM) for --pred")
    parser.add_argument("--tolerance-ms", type=positive_float, default=10.0,
                        help="stamp association tolerance for --pred/--gt (default 10 ms)")
    parser.add_argument("--table", nargs=2, metavar=("RUN_RGB", "RUN_RGBD"), help="write Table 2 from two runs")
    parser.add_argument("--splits", nargs="+", metavar="NAME", help="test splits of Table 2")
    parser.add_argument("--pf", action="store_true", help="also smooth the poses with the particle filter")
    add_filter_arguments(parser)
    parser.add_argument("--sigma-from", metavar="SPLIT", help="set the filter's sigmas, gates and position random "
                        "walk from the run's errors on this held-out split (e.g. val) instead of --sigma")
    parser.add_argument("--map", type=Path, metavar="MAPDIR", help="LiDAR map of the training split (build-map): "
                        "also run the filter with the map and ICP (with RUN or --table)")
    parser.add_argument("--odometry", action="store_true", help="also filter with the camera's motion from LiDAR "
                        "odometry over the split's scans, and take the odometry consensus of the CNN poses (RUN: the "
                        "'odom' and 'cons' sections; --table: the '+ odometry' and '+ consensus' rows); with --map "
                        "the map stage predicts with it too")
    parser.add_argument("--consensus-window", type=positive_float, default=12.0, metavar="S",
                        help="with --odometry: the consensus looks at the CNN poses of the last S seconds (default 12)")
    parser.add_argument("--offline-window", type=positive_float, default=24.0, metavar="S",
                        help="with --odometry: the offline consensus looks at the CNN poses of S seconds before and "
                        "S after each frame (default 24; RUN: the 'offline' section; --table: the '+ offline "
                        "consensus' rows)")
    parser.add_argument("--consensus-radius", type=positive_float, default=2.0, metavar="K",
                        help="with --odometry: carried CNN poses within K position sigmas of each other agree "
                        "(default 2)")
    parser.add_argument("--range-only", action="store_true", help="query the rgbd network on its range channel "
                        "alone (RUN: every output; --table: two more rows); for a season other than the training one")
    parser.add_argument("--gated", action="store_true", help="query the rgbd network on its range channel alone "
                        "where the image is unlike every training frame's colour statistics, with its colour "
                        "elsewhere (RUN: every output; --table: more rows)")
    parser.add_argument("--retrieval", action="store_true", help="--table: one more row, the retrieval baseline "
                        "(retrieve-poses): each frame takes the pose of the training frame whose normalised-gradient "
                        "image is nearest")
    parser.add_argument("--test-crops", type=positive_int, default=1, metavar="K",
                        help="query each image with K crops spread across its width and take the median of "
                        "their poses (default 1: the centre crop)")
    parser.add_argument("--device", default="cpu", help="torch device for the network (default cpu)")
    parser.add_argument("--batch-size", type=positive_int, default=32, help="inference batch size")
    parser.add_argument("--which", choices=("best", "last", "swa"), default="best",
                        help="checkpoint to load (swa: the weight average of train-reloc --swa-epochs)")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="OUTDIR", help="output folder")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    add_verbose(parser)
    return parser


def _mode(args: argparse.Namespace) -> str:
    modes = [name for name, given in (("run", args.run is not None), ("pred", args.pred or args.gt),
                                      ("table", args.table)) if given]
    if len(modes) != 1:
        raise UsageError("give exactly one of RUN --split NAME, --pred PRED.tum --gt GT.tum, "
                         f"or --table RUN_RGB RUN_RGBD (got {modes or 'none'})")
    mode = modes[0]
    if mode == "run" and not args.split:
        raise UsageError("RUN needs --split NAME")
    if mode == "pred" and (args.pred is None or args.gt is None):
        raise UsageError("--pred and --gt go together")
    if mode == "table" and not args.splits:
        raise UsageError("--table needs --splits S1 [S2 ...]")
    for flag, given in (("--map", args.map is not None), ("--odometry", args.odometry)):
        if given and mode == "pred":
            raise UsageError(f"{flag} needs the scans of a dataset split: use it with RUN --split NAME or --table")
    for flag, given in (("--range-only", args.range_only), ("--gated", args.gated),
                        ("--test-crops", args.test_crops != 1)):
        if given and mode == "pred":
            raise UsageError(f"{flag} queries a network: use it with RUN --split NAME or --table")
    if args.retrieval and mode != "table":
        raise UsageError("--retrieval is a row of --table; for one split use retrieve-poses and --pred")
    if args.range_only and args.gated and mode == "run":
        raise UsageError("RUN: give one of --range-only and --gated (--table takes both)")
    if args.sigma_from and mode == "pred":
        raise UsageError("--sigma-from needs a run (RUN or --table); with --pred give --sigma-position and "
                         "--sigma-orientation")
    return mode


def run_filter_config(predictor: Any, dataset: Path, args: argparse.Namespace) -> tuple[Any, Any]:
    """The filter settings and, with ``--sigma-from``, the map model's: from the flags, or matched to
    the run's errors on ``--sigma-from`` (the spread of the particles drawn around a CNN pose too)."""
    config = filter_config(args)
    if not args.sigma_from:
        return config, None
    from fusionloc.dataset.layout import read_manifest
    from fusionloc.reloc.evaluate import map_seed_config, noise_matched_config
    from fusionloc.reloc.map_likelihood import MapConfig

    truth = read_manifest(dataset, args.sigma_from).T_world_cam
    T_pred = predictor.predict_split(dataset, args.sigma_from, batch_size=args.batch_size)
    config = noise_matched_config(config, T_pred, truth)
    log.info("filter sigmas from split %r: position %.3f m, quaternion %.4f", args.sigma_from,
             config.sigma_position_m, config.sigma_orientation)
    map_config = map_seed_config(MapConfig(), T_pred, truth)
    if args.map is not None:
        log.info("map seeds from split %r: %s m per world axis", args.sigma_from,
                 ", ".join(f"{v:.2f}" for v in map_config.seed_position_std_m or ()))
    return config, map_config


def split_filter_configs(predictor: Any, run_dir: str, dataset: Path,
                         args: argparse.Namespace) -> Callable[[str], tuple[Any, Any]]:
    """split -> the filter and map settings of :func:`run_filter_config`. A gated query has two, matched
    to the network's errors with its colour and on range alone; a split takes those of the query most
    of its frames get."""
    if not predictor.gated:
        fixed = run_filter_config(predictor, dataset, args)
        return lambda split: fixed
    from fusionloc.reloc.inference import load_run

    by_mode = {familiar: run_filter_config(load_run(run_dir, device=args.device, which=args.which,
                                                    range_only=not familiar, crops=args.test_crops), dataset, args)
               for familiar in (True, False)}

    return lambda split: by_mode[bool(predictor.split_familiar(dataset, split).mean() >= 0.5)]


def consensus_configs(args: argparse.Namespace) -> tuple[Any, Any]:
    """The causal and the offline ConsensusConfig of --consensus-window, --offline-window and
    --consensus-radius."""
    from dataclasses import replace

    from fusionloc.reloc.consensus import ConsensusConfig

    return (ConsensusConfig(window_s=args.consensus_window, radius_sigmas=args.consensus_radius),
            replace(ConsensusConfig.offline(args.offline_window), radius_sigmas=args.consensus_radius))


def load_map(args: argparse.Namespace, map_config: Any) -> tuple[Any, Any, Any]:
    """(the map, its likelihood model, the ICP refiner) of ``--map``."""
    from fusionloc.reloc.lidar_map import read_map
    from fusionloc.reloc.track import map_stage

    lidar_map = read_map(args.map)
    log.info("map %s: %d points of split %r in frame %r", args.map, len(lidar_map), lidar_map.info.get("split"),
             lidar_map.frame)
    return (lidar_map, *map_stage(lidar_map, map_config, "--sigma-from SPLIT"))


def gate_info(predictor: Any, dataset: Path, split: str) -> dict[str, Any]:
    """For a gated query: how many frames of the split were familiar (queried with their colour)."""
    if not predictor.gated:
        return {}
    familiar = predictor.split_familiar(dataset, split)
    log.info("gated query: %d of %d frames look like the training season (queried with their colour)",
             int(familiar.sum()), len(familiar))
    return {"gated": {"familiar_frames": int(familiar.sum()), "frames": len(familiar)}}


def _report(ev: Any, out: Path) -> None:
    for section, values in ev.metrics().items():
        print(f"{section:>4}: {values['frames']} frames, translation median {values['translation_median_m']:.3f} m, "
              f"rotation median {values['rotation_median_deg']:.2f} deg")
    if ev.filtered is not None:
        from fusionloc.reloc.evaluate import filter_warning

        print(f"filter events: {ev.filtered.event_counts()}")
        warning = filter_warning(ev.filtered, ev.pf_config)
        if warning:
            log.warning("%s", warning)
    print(f"wrote {out}")


def _run_mode(args: argparse.Namespace) -> int:
    from fusionloc.reloc.eval_io import write_evaluation
    from fusionloc.reloc.evaluate import odometry_filter
    from fusionloc.reloc.inference import load_run
    from fusionloc.reloc.split_eval import evaluate_map, evaluate_run, run_dataset, split_motions

    dataset = run_dataset(args.run, args.dataset)
    predictor = load_run(args.run, device=args.device, which=args.which, range_only=args.range_only,
                         gated=args.gated, crops=args.test_crops)
    filtering = args.pf or args.map is not None or args.odometry
    config, map_config = (None, None)
    if filtering:
        config, map_config = split_filter_configs(predictor, args.run, dataset, args)(args.split)
    ev = evaluate_run(predictor, args.run, dataset, args.split, config if args.pf else None,
                      batch_size=args.batch_size, seed=args.seed)
    if args.odometry:
        assert config is not None   # run_filter_config ran: --odometry was given
        ev = odometry_filter(ev, split_motions(dataset, args.split, ev.stamps_ns), config, args.seed,
                             *consensus_configs(args))
    if args.map is not None:
        assert config is not None   # run_filter_config ran: --map was given
        ev = evaluate_map(ev, dataset, args.split, config, load_map(args, map_config), args.seed)
    info = {"source": {"run": str(args.run), "dataset": str(dataset), "split": args.split,
                       "channels": predictor.channels, "range_only": args.range_only, "checkpoint": args.which,
                       "sigma_from": args.sigma_from, "map": None if args.map is None else str(args.map),
                       "odometry": args.odometry, "test_crops": args.test_crops,
                       **gate_info(predictor, dataset, args.split)}}
    write_evaluation(args.output, ev, train_positions_m=predictor.train_positions_m, info=info,
                     title=f"{args.split} ({predictor.channels})", overwrite=args.overwrite)
    _report(ev, args.output)
    return 0


def _pred_mode(args: argparse.Namespace) -> int:
    from fusionloc.dataset.tum import read_tum
    from fusionloc.reloc.eval_io import write_evaluation
    from fusionloc.reloc.evaluate import evaluate_sequence
    from fusionloc.reloc.metrics import associate

    stamps_pred, T_pred = read_tum(args.pred)
    stamps_gt, T_gt = read_tum(args.gt)
    match = associate(stamps_pred, stamps_gt, int(round(args.tolerance_ms * 1e6)), str(args.pred), str(args.gt))
    if len(match.unmatched_a_ns) or len(match.unmatched_b_ns):
        log.warning("%d of %d predicted and %d of %d ground-truth stamps have no partner within %g ms",
                    len(match.unmatched_a_ns), len(stamps_pred), len(match.unmatched_b_ns), len(stamps_gt),
                    args.tolerance_ms)
    ev = evaluate_sequence(stamps_pred[match.index_a], T_pred[match.index_a], T_gt[match.index_b],
                           filter_config(args) if args.pf else None, args.seed)
    info = {
        "source": {"pred": str(args.pred), "gt": str(args.gt)},
        "association": {
            "tolerance_ms": args.tolerance_ms,
            "matched": len(match),
            "unmatched_pred": len(match.unmatched_a_ns),
            "unmatched_gt": len(match.unmatched_b_ns),
            "unmatched_pred_stamps_ns": [int(s) for s in match.unmatched_a_ns[:100]],
            "unmatched_gt_stamps_ns": [int(s) for s in match.unmatched_b_ns[:100]],
        },
    }
    write_evaluation(args.output, ev, info=info, title=args.pred.name, raw_label="measured",
                     overwrite=args.overwrite)
    _report(ev, args.output)
    return 0


def _table_mode(args: argparse.Namespace) -> int:
    from fusionloc.atomic import atomic_dir
    from fusionloc.reloc.eval_io import write_evaluation
    from fusionloc.reloc.evaluate import odometry_filter
    from fusionloc.reloc.inference import load_run
    from fusionloc.reloc.split_eval import evaluate_map, evaluate_run, run_dataset, split_motions
    from fusionloc.reloc.table2 import MAP_ODOMETRY_NOTE, format_table2, query_name, table_systems

    systems = table_systems(range_only=args.range_only, odometry=args.odometry, mapped=args.map is not None,
                            gated=args.gated, retrieval=args.retrieval)
    results: dict[str, dict[str, tuple[float, float]]] = {s.name: {} for s in systems}
    # (run, channels, range only, gated): each query of a network, named as System.query names it
    queries = [(args.table[0], "rgb", False, False), (args.table[1], "rgbd", False, False)]
    queries += [(args.table[1], "rgbd", True, False)] if args.range_only else []
    queries += [(args.table[1], "rgbd", False, True)] if args.gated else []
    motions: dict[tuple[Path, str], Any] = {}  # each split's odometry, shared by the queries
    with atomic_dir(args.output, overwrite=args.overwrite) as tmp:
        for run_dir, channels, range_only, gated in queries:
            predictor = load_run(run_dir, device=args.device, which=args.which, range_only=range_only, gated=gated,
                                 crops=args.test_crops)
            if predictor.channels != channels:
                raise FilterError(f"{run_dir}: Table 2 needs a {channels} run here, this run is {predictor.channels}")
            query = query_name(channels, range_only, gated)
            dataset = run_dataset(run_dir, args.dataset)
            if channels == "rgb":
                training = (dataset, predictor.train_split)  # the retrieval row's database
            configs = split_filter_configs(predictor, run_dir, dataset, args)
            mapping = load_map(args, configs(args.splits[0])[1]) if args.map is not None and query == "rgbd" else None
            for split in args.splits:
                config, _ = configs(split)
                ev = evaluate_run(predictor, run_dir, dataset, split, config, batch_size=args.batch_size,
                                  seed=args.seed)
                if args.odometry:
                    if (dataset, split) not in motions:
                        motions[dataset, split] = split_motions(dataset, split, ev.stamps_ns)
                    ev = odometry_filter(ev, motions[dataset, split], config, args.seed, *consensus_configs(args))
                if mapping is not None:
                    ev = evaluate_map(ev, dataset, split, config, mapping, args.seed)
                for system in systems:
                    if system.query == query:
                        results[system.name][split] = ev.medians(system.source)
                info = {"source": {"run": str(run_dir), "dataset": str(dataset), "split": split,
                                   "channels": channels, "range_only": range_only, "checkpoint": args.which,
                                   "sigma_from": args.sigma_from, "map": None if mapping is None else str(args.map),
                                   "odometry": args.odometry, "test_crops": args.test_crops,
                                   **gate_info(predictor, dataset, split)}}
                write_evaluation(tmp / f"{split}_{query}", ev, train_positions_m=predictor.train_positions_m,
                                 info=info, title=f"{split} ({query})", overwrite=True)
        if args.retrieval:
            _retrieval_rows(args.splits, *training, results, tmp)
        notes = [MAP_ODOMETRY_NOTE] if args.map is not None and args.odometry else []
        table = format_table2(results, args.splits, notes)
        (tmp / "table2.md").write_text(table, encoding="utf-8")
    print(table, end="")
    print(f"wrote {args.output / 'table2.md'}")
    return 0


def _retrieval_rows(splits: Sequence[str], dataset: Path, database: str,
                    results: dict[str, dict[str, tuple[float, float]]], tmp: Path) -> None:
    """Table 2's retrieval row: every split of ``dataset`` against its ``database`` split (the rgb run's
    training split), evaluated as a regressor."""
    from fusionloc.reloc.eval_io import write_evaluation
    from fusionloc.reloc.evaluate import evaluate_sequence
    from fusionloc.reloc.retrieval import RetrievalIndex
    from fusionloc.reloc.split_eval import split_truth
    from fusionloc.reloc.table2 import RETRIEVAL_SYSTEMS

    index = RetrievalIndex.from_split(dataset, database, "gradient")
    for split in splits:
        stamps_ns, T_gt = split_truth(dataset, split)
        ev = evaluate_sequence(stamps_ns, index.query_split(dataset, split)[0], T_gt)
        for system in RETRIEVAL_SYSTEMS:
            results[system.name][split] = ev.medians(system.source)
        info = {"source": {"dataset": str(dataset), "split": split, "database": database,
                           "colour_encoding": index.encoding}}
        write_evaluation(tmp / f"{split}_retrieval", ev, train_positions_m=index.T_world_cam[:, :3, 3], info=info,
                         title=f"{split} (retrieval)", raw_label="retrieved", overwrite=True)


def run(args: argparse.Namespace) -> int:
    from fusionloc.atomic import refuse_existing

    mode = _mode(args)
    refuse_existing(args.output, overwrite=args.overwrite)
    return {"run": _run_mode, "pred": _pred_mode, "table": _table_mode}[mode](args)


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
