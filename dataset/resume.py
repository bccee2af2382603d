"""The partial folder of a split being built: ``OUT/.<split>.partial`` with a ``build.yaml`` of the
bags and options, so that ``--resume`` continues only the same build and keeps its finished samples.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import yaml

from fusionloc.atomic import write_text_atomic
from fusionloc.calib.formats import Calibration
from fusionloc.dataset.options import BuildOptions, options_record
from fusionloc.errors import DatasetError

log = logging.getLogger("fusionloc.dataset.build")


def prepare_partial(partial: Path, opts: BuildOptions, bags: Sequence[str | os.PathLike[str]],
                     calib: Calibration, resume: bool) -> set[str]:
    """Create (or, resuming, check) the partial split folder; returns the samples already written."""
    record = {"options": options_record(opts), "bags": [str(Path(b).resolve()) for b in bags],
              "T_cam_lidar": np.round(calib.T_cam_lidar, 12).tolist()}
    if partial.exists() and resume:
        try:
            previous = yaml.safe_load((partial / "build.yaml").read_text(encoding="utf-8"))
        except (OSError, yaml.YAMLError):
            previous = None
        if previous != record:
            raise DatasetError(f"{partial}: cannot resume, it was started with other bags or options "
                               "(run without --resume to start over)")
    elif partial.exists():
        log.info("%s: discarding an unfinished build (use --resume to continue it)", partial)
        shutil.rmtree(partial)
    for sub in ("rgb", "range") + (("range_dense",) if opts.densify else ()):
        (partial / sub).mkdir(parents=True, exist_ok=True)
        for stale in (partial / sub).glob(".*.tmp"):  # a write cut short by kill -9 or a crash
            stale.unlink()
    write_text_atomic(partial / "build.yaml", yaml.safe_dump(record, sort_keys=False))
    return _finished_names(partial, opts.densify)


def _finished_names(partial: Path, densify: bool) -> set[str]:
    names = {p.name for p in (partial / "rgb").glob("*.png")} & {p.name for p in (partial / "range").glob("*.png")}
    if densify:
        names &= {p.name for p in (partial / "range_dense").glob("*.png")}
    return names
