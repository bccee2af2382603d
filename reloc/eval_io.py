"""Write an :class:`~fusionloc.reloc.evaluate.Evaluation` to a folder, atomically, and read back the
filter settings it used.

``OUT/pred.tum``, ``OUT/pf.tum`` (with the filter), ``OUT/odom.tum`` (the filter with LiDAR odometry),
``OUT/cons.tum`` and ``OUT/offline.tum`` (the odometry consensus, causal and offline), ``OUT/map.tum`` and
``OUT/icp.tum`` (with the map), ``OUT/gt.tum``,
``OUT/errors.csv`` (one row per frame), ``OUT/metrics.yaml`` (sections ``raw``, ``pf``, ``odom``, ``cons``,
``offline``, ``map``, ``icp``, the filter, consensus and map settings and
what they did), ``OUT/trajectory.png``,
``OUT/error_cdf.png`` and, with the map or the consensus, ``OUT/error_time.png``.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import yaml
from numpy.typing import NDArray

from fusionloc.atomic import atomic_dir
from fusionloc.dataset.tum import stamps_ns_to_text, write_tum
from fusionloc.errors import FilterError
from fusionloc.reloc.consensus import ConsensusSequence
from fusionloc.reloc.evaluate import Evaluation
from fusionloc.reloc.map_likelihood import MapConfig
from fusionloc.reloc.odometry import registered
from fusionloc.reloc.particle_filter import FilterConfig
from fusionloc.reloc.plots import plot_error_cdf, plot_error_time, plot_trajectory

# each consensus section: its label in the plots and TUM headers, and the key of its settings in metrics.yaml
CONSENSUS_SECTIONS = {"cons": ("odometry consensus", "consensus"),
                      "offline": ("offline odometry consensus", "offline_consensus")}


def format_errors_csv(ev: Evaluation) -> str:
    """Per-frame errors: stamp, raw translation/rotation and, with the filter, filtered ones and the event."""
    out = io.StringIO()
    head = ["frame", "stamp_s", "raw_translation_m", "raw_rotation_deg"]
    if ev.filtered is not None:
        head += ["pf_translation_m", "pf_rotation_deg", "pf_event"]
    stages = ev.stage_errors()
    if ev.odometry is not None:
        head += ["odom_translation_m", "odom_rotation_deg", "odom_event"]
    agreed = consensus_sections(ev)
    for name in agreed:
        head += [f"{name}_translation_m", f"{name}_rotation_deg", f"{name}_support"]
    if ev.mapped is not None:
        head += ["map_translation_m", "map_rotation_deg", "map_event", "icp_translation_m", "icp_rotation_deg",
                 "icp_accepted"]
    out.write(",".join(head) + "\n")
    stamps_text = stamps_ns_to_text(ev.stamps_ns)
    for i, stamp in enumerate(stamps_text):
        row = [str(i), stamp, f"{ev.raw_translation_m[i]:.6f}", f"{ev.raw_rotation_deg[i]:.6f}"]
        if ev.filtered is not None and ev.pf_translation_m is not None and ev.pf_rotation_deg is not None:
            row += [f"{ev.pf_translation_m[i]:.6f}", f"{ev.pf_rotation_deg[i]:.6f}", ev.filtered.events[i]]
        if ev.odometry is not None:
            odom_t, odom_r = stages["odom"]
            row += [f"{odom_t[i]:.6f}", f"{odom_r[i]:.6f}", ev.odometry.events[i]]
        for name, sequence in agreed.items():
            cons_t, cons_r = stages[name]
            row += [f"{cons_t[i]:.6f}", f"{cons_r[i]:.6f}", str(int(sequence.support[i]))]
        if ev.mapped is not None:
            (map_t, map_r), (icp_t, icp_r) = stages["map"], stages["icp"]
            row += [f"{map_t[i]:.6f}", f"{map_r[i]:.6f}", ev.mapped.filtered.events[i], f"{icp_t[i]:.6f}",
                    f"{icp_r[i]:.6f}", str(int(ev.mapped.icp_accepted[i]))]
        out.write(",".join(row) + "\n")
    return out.getvalue()


def consensus_sections(ev: Evaluation) -> dict[str, ConsensusSequence]:
    """The consensus sequences of an evaluation by section name: 'cons' (causal) and 'offline'."""
    return {name: seq for name, seq in (("cons", ev.consensus), ("offline", ev.offline_consensus)) if seq is not None}


def metrics_document(ev: Evaluation, info: Mapping[str, object] | None = None) -> dict[str, object]:
    """The content of ``metrics.yaml``: metric sections, filter settings and events, and ``info``."""
    doc: dict[str, object] = dict(ev.metrics())
    if ev.filtered is not None and ev.pf_config is not None:
        doc["filter"] = {"config": ev.pf_config.to_dict(), "events": ev.filtered.event_counts()}
    if ev.odometry is not None and ev.motions is not None:
        doc["odometry_filter"] = {"events": ev.odometry.event_counts(),
                                  "motions": int(registered(ev.motions).sum())}
    for name, sequence in consensus_sections(ev).items():
        doc[CONSENSUS_SECTIONS[name][1]] = {
            "config": sequence.config.to_dict(), "radius_m": sequence.radius_m,
            "support_median": float(np.median(sequence.support))}
    if ev.mapped is not None:
        doc["map_filter"] = {"map": ev.mapped.map_source, "config": ev.mapped.map_config.to_dict(),
                             "events": ev.mapped.filtered.event_counts(), "icp": ev.mapped.icp_config.to_dict(),
                             "icp_accepted": int(ev.mapped.icp_accepted.sum())}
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


def read_map_config(path: str | os.PathLike[str]) -> MapConfig | None:
    """The map model's settings (``map_filter: config:``) of an evaluation's ``metrics.yaml``, or None
    when it ran without a map."""
    from fusionloc.reloc.run_config import read_config

    section = read_config(path).get("map_filter")
    config = section.get("config") if isinstance(section, dict) else None
    if config is None:
        return None
    if not isinstance(config, dict):
        raise FilterError(f"{path}: map_filter: config: expected a mapping")
    try:
        return MapConfig.from_dict(config)
    except (FilterError, TypeError) as err:
        raise FilterError(f"{path}: map_filter: config: {err}") from err


def write_evaluation(out_dir: str | os.PathLike[str], ev: Evaluation, *, train_positions_m: NDArray[np.float64]
                     | None = None, info: Mapping[str, object] | None = None, title: str = "",
                     raw_label: str = "PoseNet", overwrite: bool = False) -> Path:
    """Write every output of one evaluation into ``out_dir`` (replaced as a whole with ``overwrite``)."""
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        write_tum(tmp / "pred.tum", ev.stamps_ns, ev.T_world_cam_raw, "regressed poses T_world_cam")
        write_tum(tmp / "gt.tum", ev.stamps_ns, ev.T_world_cam_gt, "ground truth T_world_cam")
        if ev.filtered is not None:
            write_tum(tmp / "pf.tum", ev.stamps_ns, ev.filtered.T_world_cam, "particle filter T_world_cam")
        extra: dict[str, NDArray[np.float64]] = {}
        if ev.odometry is not None:
            write_tum(tmp / "odom.tum", ev.stamps_ns, ev.odometry.T_world_cam,
                      "particle filter with LiDAR odometry, T_world_cam")
            extra["PF + odometry"] = ev.odometry.T_world_cam[:, :3, 3]
        for name, sequence in consensus_sections(ev).items():
            label = CONSENSUS_SECTIONS[name][0]
            write_tum(tmp / f"{name}.tum", ev.stamps_ns, sequence.T_world_cam,
                      f"{label} of the regressed poses, T_world_cam")
            extra[label] = sequence.T_world_cam[:, :3, 3]
        if ev.mapped is not None:
            write_tum(tmp / "map.tum", ev.stamps_ns, ev.mapped.filtered.T_world_cam,
                      "particle filter with the LiDAR map, T_world_cam")
            write_tum(tmp / "icp.tum", ev.stamps_ns, ev.mapped.T_world_cam_icp, "+ ICP refinement, T_world_cam")
            extra |= {"PF + map": ev.mapped.filtered.T_world_cam[:, :3, 3],
                      "+ ICP": ev.mapped.T_world_cam_icp[:, :3, 3]}
        (tmp / "errors.csv").write_text(format_errors_csv(ev), encoding="utf-8")
        doc = metrics_document(ev, info)
        (tmp / "metrics.yaml").write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
        filtered_m = None if ev.filtered is None else ev.filtered.T_world_cam[:, :3, 3]
        plot_trajectory(tmp / "trajectory.png", ev.T_world_cam_gt[:, :3, 3], ev.T_world_cam_raw[:, :3, 3],
                        filtered_m, train_positions_m, title, raw_label, extra)
        trans = {raw_label: ev.raw_translation_m}
        rot = {raw_label: ev.raw_rotation_deg}
        if ev.pf_translation_m is not None and ev.pf_rotation_deg is not None:
            trans[f"{raw_label} + PF"] = ev.pf_translation_m
            rot[f"{raw_label} + PF"] = ev.pf_rotation_deg
        errors = ev.stage_errors()
        for name, label in (("odom", f"{raw_label} + PF + odometry"), ("cons", f"{raw_label} + consensus"),
                            ("offline", f"{raw_label} + offline consensus"), ("map", f"{raw_label} + PF + map"),
                            ("icp", "+ ICP")):
            if name in errors:
                trans[label], rot[label] = errors[name]
        plot_error_cdf(tmp / "error_cdf.png", trans, rot)
        if ev.mapped is not None or ev.consensus is not None:
            plot_error_time(tmp / "error_time.png", (ev.stamps_ns - ev.stamps_ns[0]) * 1e-9, trans, rot)
    return Path(out_dir)
