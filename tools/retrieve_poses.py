"""`retrieve-poses`: the pose of the most alike database frame for every frame of a split (a place
retrieval baseline beside PoseNet, :mod:`fusionloc.reloc.retrieval`), as a TUM trajectory that
``eval-reloc --pred`` scores and filters."""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Sequence
from pathlib import Path

from fusionloc.tools.cli import add_verbose, run_main

log = logging.getLogger("retrieve-poses")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="retrieve-poses",
        description="Give every frame of a dataset split the pose of the database frame whose image looks most "
                    "alike (Euclidean distance of small encoded images), written as a TUM trajectory at the "
                    "split's stamps: a retrieval baseline to compare PoseNet with (eval-reloc --pred).")
    parser.add_argument("dataset", metavar="DATASET", type=Path, help="dataset folder written by build-dataset")
    parser.add_argument("--split", required=True, help="split to localise")
    parser.add_argument("--database", default="train", help="split whose frames and poses are retrieved "
                                                            "(default train)")
    parser.add_argument("--colour-encoding", choices=("rgb", "gradient", "invariant"), default="gradient",
                        help="descriptor channels: the colour, or the normalised gradient of the grey image "
                             "(default) or of the illumination-invariant image (as train-reloc --colour-encoding)")
    parser.add_argument("-o", "--out", required=True, type=Path, metavar="PRED.tum", help="output TUM file")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output")
    add_verbose(parser)
    return parser


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from fusionloc.atomic import refuse_existing
    from fusionloc.dataset.tum import write_tum
    from fusionloc.reloc.retrieval import RetrievalIndex
    from fusionloc.reloc.split_eval import split_truth

    refuse_existing(args.out, overwrite=args.overwrite)
    stamps_ns, _ = split_truth(args.dataset, args.split)
    start = time.perf_counter()
    index = RetrievalIndex.from_split(args.dataset, args.database, args.colour_encoding)
    T_world_cam, distance = index.query_split(args.dataset, args.split)
    elapsed = time.perf_counter() - start
    log.info("%d frames of %r against %d of %r in %.1f s (%.0f frames/s)", len(T_world_cam), args.split,
             len(index.T_world_cam), args.database, elapsed, (len(T_world_cam) + len(index.T_world_cam)) / elapsed)
    write_tum(args.out, stamps_ns, T_world_cam,
              comment=f"retrieve-poses {args.dataset} --split {args.split} --database {args.database} "
                      f"--colour-encoding {args.colour_encoding}")
    print(f"{args.out}: {len(T_world_cam)} poses, descriptor distance median {float(np.median(distance)):.3g}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
