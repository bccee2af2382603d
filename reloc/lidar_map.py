"""A point-cloud map of a dataset split: its LiDAR scans in the world frame through their ground-truth
poses, voxel-downsampled, with normals; stored as ``MAP/map.ply`` (Open3D, CloudCompare) and
``MAP/map.yaml`` (frame, voxel size, split, source bags, how it was built).

The split itself holds images and range PNGs only, so the scans are read again from the split's
source bags (``dataset.yaml``: ``splits.<split>.bags``), paired with the images exactly as
``build-dataset`` paired them (:func:`fusionloc.dataset.stream.pair_frames`), and matched to the
split's samples by image stamp. Each scan is motion-compensated to its image stamp through the
split's ground-truth track when the cloud has a per-point time field
(:func:`fusionloc.dataset.deskew.deskew_points`), then mapped by
``p_world = T_world_cam(t_image) @ T_cam_lidar @ p_lidar``.

The map also keeps its route, ``MAP/route.tum``: the split's ground-truth camera poses, the places
and headings from which it was seen. The filter draws some of its candidates along it, so that it
can find itself on the map however far off the CNN is.

Consistency rule (optional, ``min_passes``): a voxel is kept only when it was seen on at least that
many passes; observations of one voxel more than ``pass_gap_s`` apart belong to separate passes, so
a pedestrian or a car that moved between two passes is dropped while the static scene stays.
"""

from __future__ import annotations

import datetime as _dt
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from fusionloc import __version__
from fusionloc.config import read_yaml_mapping
from fusionloc.dataset.poses import PoseTrack
from fusionloc.dataset.tum import read_tum, write_tum
from fusionloc.errors import DatasetError, FormatError

Array = NDArray[np.float64]
log = logging.getLogger(__name__)

MAP_PLY, MAP_YAML, ROUTE_TUM = "map.ply", "map.yaml", "route.tum"
NORMAL_NEIGHBOURS = 20
DESKEW_TOLERANCE_NS = 150_000_000  # a scan's first and last points lie up to one revolution beyond a pose


@dataclass(frozen=True)
class MapOptions:
    """How a map is built: voxel size (m), the consistency rule and the range of points kept (m)."""

    voxel_m: float = 0.1
    min_passes: int = 1
    pass_gap_s: float = 20.0
    max_range_m: float = 60.0
    min_range_m: float = 1.0

    def __post_init__(self) -> None:
        for name in ("voxel_m", "pass_gap_s", "max_range_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise DatasetError(f"map option {name}: expected a finite value > 0, got {value}")
        if self.min_passes < 1:
            raise DatasetError(f"map option min_passes: expected >= 1, got {self.min_passes}")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise DatasetError(f"map option min_range_m: expected in [0, max_range_m), got {self.min_range_m}")


@dataclass(frozen=True)
class LidarMap:
    """Map points (N,3) and unit normals (N,3) in the world frame ``frame``, with its ``map.yaml``,
    and the camera poses it was built from (its route, ``T_world_cam`` at the image stamps; None for a
    map without one)."""

    points_world: Array
    normals_world: Array
    info: dict[str, Any]
    source: str = ""
    route: PoseTrack | None = None

    @property
    def frame(self) -> str:
        return str(self.info.get("frame", ""))

    @property
    def voxel_m(self) -> float:
        return float(self.info.get("voxel_m", 0.1))

    def __len__(self) -> int:
        return len(self.points_world)


@dataclass(frozen=True)
class SplitScan:
    """One sample's scan: ``points_lidar`` (M,3) and per-point stamps (M,) ns or None, at image ``stamp_ns``."""

    frame: int
    stamp_ns: int
    points_lidar: Array
    times_ns: NDArray[np.int64] | None


def split_sources(dataset: str | os.PathLike[str], split: str) -> tuple[list[dict[str, Any]], str, Array]:
    """(the split's bag records, its world frame, T_cam_lidar (4,4)) from ``dataset.yaml``."""
    from fusionloc.dataset.layout import read_dataset_yaml

    data = read_dataset_yaml(dataset)
    source = f"{Path(dataset) / 'dataset.yaml'}"
    splits = data.get("splits")
    entry = splits.get(split) if isinstance(splits, dict) else None
    if not isinstance(entry, dict) or not entry.get("bags"):
        raise DatasetError(f"{source}: splits.{split}.bags: no source bags recorded for split {split!r}")
    bags = [b for b in entry["bags"] if isinstance(b, dict)]
    frames = {str(b.get("world_frame", "")) for b in bags}
    if len(frames) != 1:
        raise DatasetError(f"{source}: splits.{split}.bags: the bags give different world frames {sorted(frames)}")
    calib = data.get("calibration")
    T = np.asarray(calib.get("T_cam_lidar") if isinstance(calib, dict) else None, dtype=np.float64)
    if T.shape != (4, 4):
        raise DatasetError(f"{source}: calibration.T_cam_lidar: expected a 4x4 matrix")
    return bags, frames.pop(), T


def split_scans(dataset: str | os.PathLike[str], split: str, *, with_times: bool = True) -> Iterator[SplitScan]:
    """The scans of a split's samples, read from its source bags, in manifest order.

    Samples are paired and matched as ``build-dataset`` made them; ``frame`` indexes the manifest.
    Raises :class:`DatasetError` when a bag is missing or a sample's scan cannot be found.
    """
    from fusionloc.dataset.bagread import Bag
    from fusionloc.dataset.deskew import point_times_ns
    from fusionloc.dataset.deskew import time_field as find_time_field  # the local name time_field is taken
    from fusionloc.dataset.pointcloud import decode_pointcloud2
    from fusionloc.dataset.stream import pair_frames
    from fusionloc.dataset.tum import read_tum

    bags, _, _ = split_sources(dataset, split)
    stamps_ns, _ = read_tum(Path(dataset) / split / "poses.tum")
    frame_of = {int(s): i for i, s in enumerate(stamps_ns)}
    found = 0
    for record in bags:
        path = Path(str(record.get("path", "")))
        if not path.exists():
            raise DatasetError(f"{Path(dataset) / 'dataset.yaml'}: source bag {path} of split {split!r} not found "
                               "(the map and the scans are read from the split's bags)")
        lidar, image = str(record["lidar_topic"]), str(record["image_topic"])
        tol_s = record.get("sync_tolerance_s")
        with Bag(path) as bag:
            scan_index, _, image_ns = pair_frames(bag, lidar, image, None if tol_s is None else
                                                  int(round(float(tol_s) * 1e9)))
            wanted = {int(s): frame_of[int(t)] for s, t in zip(scan_index, image_ns, strict=True)
                      if int(t) in frame_of}
            time_field: str | None = None
            for k, (conn, _, raw) in enumerate(bag.messages([lidar])):
                if k not in wanted:
                    continue
                msg = bag.deserialize(raw, conn.msgtype, conn.topic)
                if with_times and time_field is None:
                    time_field = find_time_field(f.name for f in msg.fields) or ""
                cloud = decode_pointcloud2(msg, (time_field,) if time_field else (), source=f"{path}: {lidar}")
                times = point_times_ns(cloud[time_field], bag.stamp_ns(raw, lidar)) if time_field else None
                frame = wanted[k]
                found += 1
                yield SplitScan(frame, int(stamps_ns[frame]), cloud["xyz"], times)
    if found != len(stamps_ns):
        raise DatasetError(f"{Path(dataset) / split}: found the scans of {found} of {len(stamps_ns)} samples in the "
                           "split's source bags (were they rebuilt with other options?)")


def range_mask(points: Array, options: MapOptions) -> NDArray[np.bool_]:
    r2 = np.einsum("ij,ij->i", points, points)
    return (r2 >= options.min_range_m**2) & (r2 <= options.max_range_m**2)


def _voxel_keys(points_world: Array, voxel_m: float) -> NDArray[np.int64]:
    """One int64 key per point from its voxel index (21 bits per axis, offset to be non-negative)."""
    idx = np.floor(points_world / voxel_m).astype(np.int64) + (1 << 20)
    if np.any(idx < 0) or np.any(idx >= (1 << 21)):
        raise DatasetError(f"map: points beyond +-{(1 << 20) * voxel_m:g} m of the origin at voxel {voxel_m} m")
    return (idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2]


def accumulate_map(frames: Iterator[tuple[int, Array]], options: MapOptions) -> tuple[Array, dict[str, int]]:
    """Voxel centroids (K,3) of world points given as ``(stamp_ns, points_world (M,3))`` per frame,
    with the consistency rule applied; also counts for the map's YAML."""
    keys_l, sums_l, counts_l, stamps_l = [], [], [], []
    n_frames = n_points = 0
    for stamp_ns, pts in frames:
        n_frames += 1
        n_points += len(pts)
        if not len(pts):
            continue
        keys = _voxel_keys(pts, options.voxel_m)
        uniq, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
        sums = np.zeros((len(uniq), 3))
        np.add.at(sums, inverse, pts)
        keys_l.append(uniq)
        sums_l.append(sums)
        counts_l.append(counts)
        stamps_l.append(np.full(len(uniq), stamp_ns, dtype=np.int64))
    if not keys_l:
        raise DatasetError("map: no scan point within the range limits; the map would be empty")
    keys, sums = np.concatenate(keys_l), np.concatenate(sums_l)
    counts, stamps = np.concatenate(counts_l), np.concatenate(stamps_l)
    order = np.lexsort((stamps, keys))
    keys, sums, counts, stamps = keys[order], sums[order], counts[order], stamps[order]
    first = np.ones(len(keys), dtype=bool)
    first[1:] = keys[1:] != keys[:-1]
    voxel = np.cumsum(first) - 1
    # a new pass: the voxel's first observation, or one more than pass_gap_s after the previous one
    new_pass = first.copy()
    new_pass[1:] |= (stamps[1:] - stamps[:-1]) > int(options.pass_gap_s * 1e9)
    passes = np.bincount(voxel, weights=new_pass)
    total = np.zeros((voxel[-1] + 1, 3))
    np.add.at(total, voxel, sums)
    n = np.bincount(voxel, weights=counts)
    centroids = total / n[:, None]
    keep = passes >= options.min_passes
    stats = {"frames": n_frames, "scan_points": n_points, "voxels": int(len(centroids)),
             "dropped_by_passes": int((~keep).sum())}
    return centroids[keep], stats


def estimate_normals(points: Array, radius_m: float) -> Array:
    """Unit normals (N,3) by Open3D's PCA over the nearest neighbours within ``radius_m``."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=NORMAL_NEIGHBOURS))
    return np.asarray(cloud.normals, dtype=np.float64)


def map_normals(points_world: Array, voxel_m: float) -> Array:
    """A map's unit normals (N,3): PCA over the nearest neighbours within 4 voxels."""
    return estimate_normals(points_world, 4.0 * voxel_m)


def build_split_map(dataset: str | os.PathLike[str], split: str, options: MapOptions | None = None,
                    *, progress: bool = False) -> LidarMap:
    """The map of ``split`` of ``dataset`` (see the module docstring)."""
    from tqdm import tqdm

    from fusionloc.dataset.deskew import deskew_points

    opts = options or MapOptions()
    bags, world_frame, T_cam_lidar = split_sources(dataset, split)
    stamps_ns, T_world_cam = read_tum(Path(dataset) / split / "poses.tum")
    track = PoseTrack(stamps_ns, T_world_cam @ T_cam_lidar, world_frame, "lidar")
    deskewed = {"yes": 0, "no": 0}

    def world_points() -> Iterator[tuple[int, Array]]:
        for scan in tqdm(split_scans(dataset, split), total=len(stamps_ns), desc=f"map of {split}", unit="scan",
                         disable=not progress):
            pts, keep = scan.points_lidar, range_mask(scan.points_lidar, opts)
            moved = None
            if scan.times_ns is not None:
                moved = deskew_points(pts[keep], scan.times_ns[keep], scan.stamp_ns, track, np.eye(4),
                                      DESKEW_TOLERANCE_NS)
            deskewed["yes" if moved is not None else "no"] += 1
            local = pts[keep] if moved is None else moved
            T = T_world_cam[scan.frame] @ T_cam_lidar  # p_world = T_world_cam @ T_cam_lidar @ p_lidar
            yield scan.stamp_ns, local @ T[:3, :3].T + T[:3, 3]

    points, stats = accumulate_map(world_points(), opts)
    if len(points) < 3:
        raise DatasetError(f"{Path(dataset) / split}: the map holds {len(points)} points after the consistency rule "
                           f"(min_passes {opts.min_passes}); need at least 3")
    info: dict[str, Any] = {
        "fusionloc_map": 1, "frame": world_frame, "voxel_m": opts.voxel_m, "split": split,
        "dataset": str(Path(dataset).resolve()), "source_bags": [str(b.get("path")) for b in bags],
        "poses": f"{split}/poses.tum (ground truth T_world_cam at image stamps)",
        "composition": "p_world = T_world_cam(t_image) @ T_cam_lidar @ deskew(p_lidar)",
        "T_cam_lidar": np.round(T_cam_lidar, 12).tolist(),
        "consistency": {"min_passes": opts.min_passes, "pass_gap_s": opts.pass_gap_s},
        "range_m": [opts.min_range_m, opts.max_range_m],
        "points": int(len(points)), "deskewed_scans": deskewed["yes"], "scans_without_point_times": deskewed["no"],
        **stats,
        "extent_m": [np.round(points.min(axis=0), 3).tolist(), np.round(points.max(axis=0), 3).tolist()],
        "tool": {"name": "build-map", "version": __version__},
        "created": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
    }
    info["route"] = f"{ROUTE_TUM}: the {len(T_world_cam)} poses of {split}/poses.tum"
    route = PoseTrack(stamps_ns, T_world_cam, world_frame, "camera")
    return LidarMap(points, map_normals(points, opts.voxel_m), info, str(dataset), route)


def write_map(out_dir: str | os.PathLike[str], lidar_map: LidarMap, *, overwrite: bool = False,
              fields: Any = None) -> Path:
    """``out_dir/map.ply`` (points and normals, binary) and ``out_dir/map.yaml``, atomically; with
    ``fields`` (a :class:`~fusionloc.reloc.map_likelihood.MapModel`) also its distance fields."""
    import open3d as o3d

    from fusionloc.atomic import atomic_dir

    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(lidar_map.points_world))
        cloud.normals = o3d.utility.Vector3dVector(lidar_map.normals_world)
        if not o3d.io.write_point_cloud(tmp / MAP_PLY, cloud, write_ascii=False):
            raise FormatError(f"{Path(out_dir) / MAP_PLY}: Open3D could not write the map")
        (tmp / MAP_YAML).write_text(yaml.safe_dump(lidar_map.info, sort_keys=False), encoding="utf-8")
        if lidar_map.route is not None:
            write_tum(tmp / ROUTE_TUM, lidar_map.route.stamps_ns, lidar_map.route.T_parent_child,
                      comment="the map's route: the camera poses (T_world_cam) its scans were taken from")
        if fields is not None:
            fields.save_fields(tmp)
    return Path(out_dir)


def read_map(path: str | os.PathLike[str]) -> LidarMap:
    """A map folder written by :func:`write_map` (or its ``map.yaml``); errors name the file."""
    import open3d as o3d

    root = Path(path)
    root = root.parent if root.name in (MAP_YAML, MAP_PLY) else root
    meta, ply = root / MAP_YAML, root / MAP_PLY
    if not meta.is_file():
        raise FormatError(f"{meta}: map YAML not found; expected a folder written by build-map")
    info = read_yaml_mapping(meta)
    if not info.get("frame"):
        raise FormatError(f"{meta}: frame: missing; expected the world frame the map points are in")
    if not ply.is_file():
        raise FormatError(f"{ply}: map points not found")
    cloud = o3d.io.read_point_cloud(ply)
    points = np.asarray(cloud.points, dtype=np.float64)
    if len(points) == 0:
        raise FormatError(f"{ply}: the map is empty (no points)")
    if not np.all(np.isfinite(points)):
        raise FormatError(f"{ply}: NaN or inf in the map points")
    normals = (np.asarray(cloud.normals, dtype=np.float64) if cloud.has_normals()
               else map_normals(points, float(info.get("voxel_m", 0.1))))
    route_tum = root / ROUTE_TUM
    route = PoseTrack.from_unsorted(*read_tum(route_tum), str(info["frame"]), "camera", str(route_tum)) \
        if route_tum.is_file() else None
    return LidarMap(points, normals, info, str(root), route)


def check_map_frame(lidar_map: LidarMap, world_frame: str, what: str) -> None:
    """Raise when the map's frame differs from ``world_frame`` (the frame of the poses it serves)."""
    if lidar_map.frame != world_frame:
        raise FormatError(f"{lidar_map.source}/{MAP_YAML}: frame: the map is in {lidar_map.frame!r} but {what} is in "
                          f"{world_frame!r}; build the map from a split with the same pose source")
