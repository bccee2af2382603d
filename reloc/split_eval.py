"""Evaluating a trained run on a split of its dataset: the split's ground truth, the network's poses,
the particle filter, with LiDAR odometry the filter driven by the scans' motion, and with a map the
filter-with-map and ICP over the split's scans (the scans read back from the source bags)."""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from fusionloc.dataset.layout import read_manifest
from fusionloc.dataset.tum import read_tum
from fusionloc.errors import FilterError
from fusionloc.reloc.evaluate import Evaluation, evaluate_sequence, map_filter_sequence, map_warning
from fusionloc.reloc.icp import IcpRefiner
from fusionloc.reloc.inference import Predictor
from fusionloc.reloc.lidar_map import LidarMap, check_map_frame, split_scans, split_sources
from fusionloc.reloc.map_likelihood import MapModel
from fusionloc.reloc.metrics import check_stamps
from fusionloc.reloc.odometry import registered, scan_odometry
from fusionloc.reloc.particle_filter import FilterConfig, Scan
from fusionloc.reloc.run_config import CONFIG_FILE, read_config

Array = NDArray[np.float64]
log = logging.getLogger("eval-reloc")
ODOMETRY_WARN_FRACTION = 0.1


def run_dataset(run_dir: str | os.PathLike[str], dataset: Path | None) -> Path:
    """The dataset folder of a run: ``dataset`` if given, else the one in RUN/config.yaml."""
    if dataset is not None:
        return dataset
    path = Path(run_dir) / CONFIG_FILE
    value = read_config(path).get("dataset")
    if not value:
        raise FilterError(f"{path}: no 'dataset' field; pass --dataset DIR")
    return Path(str(value))


def split_truth(dataset: Path, split: str) -> tuple[NDArray[np.int64], Array]:
    """(stamps_ns (N,), T_world_cam (N,4,4)) of a split, from its manifest and poses.tum."""
    manifest = read_manifest(dataset, split)
    path = dataset / split / "poses.tum"
    stamps_ns, _ = read_tum(path)
    if len(stamps_ns) != len(manifest):
        raise FilterError(f"{path}: {len(stamps_ns)} poses but the manifest of split {split!r} has "
                          f"{len(manifest)} frames")
    return check_stamps(stamps_ns, str(path)), manifest.T_world_cam


def split_camera_scans(dataset: Path, split: str) -> Iterator[Scan]:
    """Each frame's scan of ``split`` in the camera frame with point times (s after the frame's stamp)."""
    _, _, T_cam_lidar = split_sources(dataset, split)
    for i, scan in enumerate(split_scans(dataset, split)):
        if scan.frame != i:
            raise FilterError(f"{dataset / split}: scans of the source bags are not in manifest order "
                              f"(frame {scan.frame} at position {i})")
        points = scan.points_lidar @ T_cam_lidar[:3, :3].T + T_cam_lidar[:3, 3]  # p_cam = T_cam_lidar @ p_lidar
        times_s = None if scan.times_ns is None else (scan.times_ns - scan.stamp_ns).astype(np.float64) * 1e-9
        yield points.astype(np.float64), times_s


def split_motions(dataset: Path, split: str, stamps_ns: NDArray[np.int64]) -> Array:
    """Each frame's camera motion T_prev_cur (N,4,4) by LiDAR odometry over the split's scans, NaN where
    the registration was refused (and for the first frame)."""
    log.info("LiDAR odometry over %d scans of split %r", len(stamps_ns), split)
    motions = scan_odometry(tqdm(split_camera_scans(dataset, split), total=len(stamps_ns), unit="scan",
                                 desc=f"odometry {split}"), stamps_ns)
    refused = int(np.count_nonzero(~registered(motions)[1:]))
    if refused > ODOMETRY_WARN_FRACTION * len(stamps_ns):
        log.warning("split %r: odometry refused %d of %d scan pairs (the filter moves at constant velocity there)",
                    split, refused, len(stamps_ns) - 1)
    return motions


def evaluate_map(ev: Evaluation, dataset: Path, split: str, config: FilterConfig,
                 mapping: tuple[LidarMap, MapModel, IcpRefiner], seed: int) -> Evaluation:
    """``ev`` with the filter-with-map and ICP run over the split's scans (predicting with ``ev``'s
    odometry motions when it has them)."""
    lidar_map, model, icp = mapping
    check_map_frame(lidar_map, split_sources(dataset, split)[1], f"split {split!r} of {dataset}")
    if lidar_map.info.get("split") == split and Path(str(lidar_map.info.get("dataset", ""))) == dataset.resolve():
        log.warning("the map was built from split %r itself: its errors are not a test", split)
    log.info("filtering %d frames of split %r with the map", len(ev.stamps_ns), split)
    run = map_filter_sequence(ev.stamps_ns, ev.T_world_cam_raw, split_camera_scans(dataset, split), config, model,
                              icp, seed, ev.motions)
    warning = map_warning(run)
    if warning:
        log.warning("split %r: %s", split, warning)
    return dataclasses.replace(ev, mapped=dataclasses.replace(run, map_source=str(lidar_map.source)))


def evaluate_run(predictor: Predictor, run_dir: str | os.PathLike[str], dataset: Path, split: str,
                 pf_config: FilterConfig | None, *, batch_size: int, seed: int) -> Evaluation:
    """The run's network (and with ``pf_config`` the filter) on ``split``, against its ground truth."""
    stamps_ns, T_gt = split_truth(dataset, split)
    log.info("predicting %d frames of split %r with %s", len(stamps_ns), split, run_dir)
    T_pred = predictor.predict_split(dataset, split, batch_size=batch_size)
    return evaluate_sequence(stamps_ns, T_pred, T_gt, pf_config, seed)
