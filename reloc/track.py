"""Relocalizing a whole recording: every frame through a :class:`Relocalizer`, in stamp order, and
the map stage's setup from a map folder and an earlier evaluation's settings."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from fusionloc.reloc.icp import IcpRefiner
from fusionloc.reloc.lidar_map import ROUTE_TUM, LidarMap, check_map_frame, read_map, split_sources
from fusionloc.reloc.map_likelihood import MapConfig, MapModel
from fusionloc.reloc.particle_filter import FilterConfig, FilteredSequence
from fusionloc.reloc.relocalizer import Relocalizer
from fusionloc.reloc.run_config import CONFIG_FILE, read_config

Array = NDArray[np.float64]
log = logging.getLogger(__name__)


@dataclass
class RelocalizedTrack:
    """Per frame (N): the output pose, the network's, the filter's estimate (the output without a map),
    the filter's covariance (N,6,6) and effective sample size (NaN without a filter), its events,
    whether ICP's gates passed, and with odometry each frame's motion T_prev_cur (N,4,4; NaN where none)."""

    T_world_cam: Array
    T_world_cam_raw: Array
    T_world_cam_filter: Array
    covariance: Array
    ess: Array
    events: list[str] = field(default_factory=list)
    icp_accepted: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    motions: Array = field(default_factory=lambda: np.zeros((0, 4, 4)))

    def filtered(self, T_world_cam: Array | None = None) -> FilteredSequence:
        """The filter's sequence with ``T_world_cam`` (default: the output poses)."""
        return FilteredSequence(self.T_world_cam if T_world_cam is None else T_world_cam, self.covariance,
                                self.ess, self.events)


def relocalize_frames(reloc: Relocalizer, frames: Iterable[tuple[int, NDArray[np.uint8], Array | None]],
                      stamps_ns: NDArray[np.int64],
                      point_times_ns: Iterator[NDArray[np.int64] | None] | None = None, *,
                      progress: bool = True) -> RelocalizedTrack:
    """Step ``reloc`` through ``frames`` ((frame, rgb, points_lidar or None) in frame order); with
    ``point_times_ns`` (one per frame, or None where a scan has no per-point times) each scan is
    motion-compensated by the map stage."""
    n = len(stamps_ns)
    track = RelocalizedTrack(np.empty((n, 4, 4)), np.empty((n, 4, 4)), np.empty((n, 4, 4)),
                             np.full((n, 6, 6), np.nan), np.full(n, np.nan), [], np.zeros(n, dtype=bool),
                             np.full((n, 4, 4), np.nan))
    for frame, rgb, points in tqdm(frames, total=n, unit="frame", disable=not progress, desc="relocalize"):
        stamp = int(stamps_ns[frame])
        times = None if point_times_ns is None else next(point_times_ns)
        T, cov = reloc.step(rgb, points, stamp, None if times is None else (times - stamp) * 1e-9)
        last = reloc.last
        assert last is not None
        track.T_world_cam[frame], track.T_world_cam_raw[frame] = T, last.T_world_cam_raw
        track.T_world_cam_filter[frame] = T if last.T_world_cam_filter is None else last.T_world_cam_filter
        track.icp_accepted[frame] = last.icp_accepted
        if last.motion is not None:
            track.motions[frame] = last.motion
        if cov is not None:
            track.covariance[frame], track.ess[frame] = cov, last.ess
        track.events.append("+".join(last.events) or "raw")
    return track


def map_stage(lidar_map: LidarMap, map_config: MapConfig | None, settings_hint: str) -> tuple[MapModel, IcpRefiner]:
    """The likelihood model and the ICP refiner of a map. Without ``map_config`` (settings matched to
    the network's errors) the defaults are used, with a warning: ``settings_hint`` names the option
    that would have given them."""
    if map_config is None:
        log.warning("map stage without %s: the particles are drawn around the CNN pose with the default spread "
                    "(%g m), too narrow for a CNN with errors of metres", settings_hint,
                    FilterConfig().init_position_m)
        map_config = MapConfig()
    if lidar_map.route is None:
        log.warning("map %s has no route (%s): the particles are drawn around the CNN pose only, so a CNN far "
                    "off never reaches the true pose; rebuild the map with build-map", lidar_map.source, ROUTE_TUM)
    return MapModel(lidar_map.points_world, map_config, lidar_map.source, lidar_map.route), \
        IcpRefiner(lidar_map.points_world, lidar_map.normals_world)


def load_map_stage(map_path: str | os.PathLike[str], run_dir: str | os.PathLike[str],
                   filter_from: str | os.PathLike[str] | None) -> tuple[MapModel, IcpRefiner]:
    """:func:`map_stage` of a map folder, checked to be in the frame of the run's training dataset,
    with the map settings of an earlier ``eval-reloc --map --sigma-from`` (``filter_from``, its
    metrics.yaml) or the defaults."""
    from fusionloc.reloc.eval_io import read_map_config

    lidar_map = read_map(map_path)
    dataset = read_config(Path(run_dir) / CONFIG_FILE).get("dataset")
    if dataset and (Path(str(dataset)) / "dataset.yaml").is_file() and lidar_map.info.get("split"):
        frame = split_sources(str(dataset), str(lidar_map.info["split"]))[1]
        check_map_frame(lidar_map, frame, f"the run's training dataset {dataset}")
    map_config = read_map_config(filter_from) if filter_from is not None else None
    return map_stage(lidar_map, map_config, "--filter-from METRICS.yaml of an evaluation with --map --sigma-from")
