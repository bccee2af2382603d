"""Write an :class:`~fusionloc.reloc.evaluate.Evaluation` to a folder, atomically, and read back the
filter settings it used.

``OUT/pred.tum``, ``OUT/pf.tum`` (with the filter), ``OUT/gt.tum``, ``OUT/errors.csv`` (one row per
frame), ``OUT/metrics.yaml`` (sections ``raw`` and ``pf``, the filter settings and what it did),
``OUT/trajectory.png`` and ``OUT/error_cdf.png``.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import yaml
from numpy.typing import NDArray

from fusionloc.atomic import atomic_dir
from fusionloc.dataset.tum import stamps_ns_to_text, write_tum
from fusionloc.errors import FilterError
from fusionloc.reloc.evaluate import Evaluation
from fusionloc.reloc.particle_filter import FilterConfig
from fusionloc.reloc.plots import plot_error_cdf, plot_trajectory


def format_errors_csv(ev: Evaluation) -> str:
    """Per-frame errors: stamp, raw translation/rotation and, with the filter, filtered ones and the event."""
    out = io.StringIO()
    head = ["frame", "stamp_s", "raw_translation_m", "raw_rotation_deg"]
    if ev.filtered is not None:
        head += ["pf_translation_m", "pf_rotation_deg", "pf_event"]
    out.write(",".join(head) + "\n")
    stamps_text = stamps_ns_to_text(ev.stamps_ns)
    for i, stamp in enumerate(stamps_text):
        row = [str(i), stamp, f"{ev.raw_translation_m[i]:.6f}", f"{ev.raw_rotation_deg[i]:.6f}"]
        if ev.filtered is not None and ev.pf_translation_m is not None and ev.pf_rotation_deg is not None:
            row += [f"{ev.pf_translation_m[i]:.6f}", f"{ev.pf_rotation_deg[i]:.6f}", ev.filtered.events[i]]
        out.write(",".join(row) + "\n")
    return out.getvalue()


def metrics_document(ev: Evaluation, info: dict[str, object] | None = None) -> dict[str, object]:
    """The content of ``metrics.yaml``: metric sections, filter settings and events, and ``info``."""
    doc: dict[str, object] = dict(ev.metrics())
    if ev.filtered is not None and ev.pf_config is not None:
        doc["filter"] = {"config": ev.pf_config.to_dict(), "events": ev.filtered.event_counts()}
    if info:
        doc.update(info)
    return doc


def read_filter_config(path: str | os.PathLike[str]) -> FilterConfig:
    """The filter settings (``filter: config:``) of an evaluation's ``metrics.yaml``."""
    from fusionloc.reloc.run_config import read_config

    section = read_config(path).get("filter")
    config = section.get("config") if isinstance(section, dict) else None
    if not isinstance(config, dict):
        raise FilterError(f"{path}: no 'filter: config:' section; expected the metrics.yaml of an evaluation "
                          "with the filter (eval-reloc --pf or --table, relocalize --gt)")
    try:
        return FilterConfig.from_dict(config)
    except (FilterError, TypeError) as err:
        raise FilterError(f"{path}: filter config: {err}") from err


def write_evaluation(out_dir: str | os.PathLike[str], ev: Evaluation, *, train_positions_m: NDArray[np.float64]
                     | None = None, info: dict[str, object] | None = None, title: str = "",
                     raw_label: str = "PoseNet", overwrite: bool = False) -> Path:
    """Write every output of one evaluation into ``out_dir`` (replaced as a whole with ``overwrite``)."""
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        write_tum(tmp / "pred.tum", ev.stamps_ns, ev.T_world_cam_raw, "regressed poses T_world_cam")
        write_tum(tmp / "gt.tum", ev.stamps_ns, ev.T_world_cam_gt, "ground truth T_world_cam")
        if ev.filtered is not None:
            write_tum(tmp / "pf.tum", ev.stamps_ns, ev.filtered.T_world_cam, "particle filter T_world_cam")
        (tmp / "errors.csv").write_text(format_errors_csv(ev), encoding="utf-8")
        doc = metrics_document(ev, info)
        (tmp / "metrics.yaml").write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
        filtered_m = None if ev.filtered is None else ev.filtered.T_world_cam[:, :3, 3]
        plot_trajectory(tmp / "trajectory.png", ev.T_world_cam_gt[:, :3, 3], ev.T_world_cam_raw[:, :3, 3],
                        filtered_m, train_positions_m, title, raw_label)
        trans = {raw_label: ev.raw_translation_m}
        rot = {raw_label: ev.raw_rotation_deg}
        if ev.pf_translation_m is not None and ev.pf_rotation_deg is not None:
            trans[f"{raw_label} + PF"] = ev.pf_translation_m
            rot[f"{raw_label} + PF"] = ev.pf_rotation_deg
        plot_error_cdf(tmp / "error_cdf.png", trans, rot)
    return Path(out_dir)
