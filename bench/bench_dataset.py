"""Dataset benchmarks: ``build-dataset-realtime-factor`` and ``pointcloud2-decode-Mpts-per-s``.

The realtime factor is recording seconds processed per wall second by ``build_split`` (with
build-dataset's default worker count, PNG writing included) on a synthetic 10 Hz drive:
VLP-16-sized scans (28,800 points with per-point time), 1280x720 rgb8 images at 30 Hz, odometry
at 50 Hz, ROS1 bag in the page cache.
The decode row compares :func:`decode_pointcloud2` with the straightforward decoder (a structured
dtype per message, then column copies) on the same messages, outputs checked equal.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from fusionloc.bench.common import BenchRow, check, median_seconds
from fusionloc.dataset.bagread import Bag
from fusionloc.dataset.bagwrite import BagWriter
from fusionloc.dataset.pointcloud import POINTFIELD_NUMPY, decode_pointcloud2
from fusionloc.sim.synth_drive import write_calibration_yaml, write_drive_bag

SCAN_FIELDS = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                        "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                        "offsets": [0, 4, 8, 16, 20, 24], "itemsize": 32})


def reference_decode(msg: Any, fields: list[str]) -> dict[str, np.ndarray]:
    """Decode the straightforward way: structured dtype per message, column copies, then the mask."""
    order = ">" if msg.is_bigendian else "<"
    dtype = np.dtype({"names": [f.name for f in msg.fields],
                      "formats": [order + POINTFIELD_NUMPY[f.datatype] for f in msg.fields],
                      "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_step})
    points = np.frombuffer(np.asarray(msg.data, dtype=np.uint8), dtype=dtype)
    x = points["x"].astype(np.float64)
    y = points["y"].astype(np.float64)
    z = points["z"].astype(np.float64)
    xyz = np.column_stack([x, y, z])
    keep = np.isfinite(xyz).all(axis=1)
    out = {"xyz": xyz[keep], "index": np.flatnonzero(keep)}
    for name in fields:
        out[name] = points[name].copy()[keep]
    return out


def _scan_messages(folder: Path, count: int) -> list[Any]:
    rng = np.random.default_rng(0)
    path = folder / "scans.bag"
    with BagWriter(path, "ros1") as bag:
        for k in range(count):
            pts = np.zeros(28_800, SCAN_FIELDS)
            pts["x"], pts["y"], pts["z"] = (rng.normal(size=(3, 28_800)) * 10).astype(np.float32)
            pts["x"][rng.random(28_800) < 0.05] = np.nan  # no-return points
            pts["intensity"] = rng.uniform(0, 100, 28_800)
            pts["ring"] = np.arange(28_800) % 16
            pts["time"] = np.linspace(0, 0.1, 28_800)
            bag.add_pointcloud2("/velodyne_points", k * 100_000_000, "velodyne", pts)
    with Bag(path) as bag:
        return [msg for _, _, msg in bag.read(["/velodyne_points"])]


def _decode_row(folder: Path, quick: bool) -> BenchRow:
    msgs = _scan_messages(folder, 10 if quick else 30)
    fields = ["intensity", "ring", "time"]
    for msg in msgs[:3]:
        ours, ref = decode_pointcloud2(msg, fields), reference_decode(msg, fields)
        assert all(np.array_equal(ours[k], ref[k]) for k in ref), "decoders disagree"
    total = sum(int(m.width) * int(m.height) for m in msgs)
    repeats = 5 if quick else 15
    t_ours = median_seconds(lambda: [decode_pointcloud2(m, fields) for m in msgs], repeats)
    t_ref = median_seconds(lambda: [reference_decode(m, fields) for m in msgs], repeats)
    ours_rate, ref_rate = total / t_ours / 1e6, total / t_ref / 1e6
    ratio = ours_rate / ref_rate
    return BenchRow("pointcloud2-decode-Mpts-per-s", ours_rate, ref_rate, "Mpts/s", ratio, ">= 1",
                    check(ratio, ">=", 1.0))


def _realtime_row(folder: Path, quick: bool) -> BenchRow:
    from fusionloc.calib.formats import read_calibration
    from fusionloc.dataset.build import build_split
    from fusionloc.dataset.options import BuildOptions

    scans = 60 if quick else 200
    bag = folder / "drive.bag"
    truth = write_drive_bag(bag, "ros1", scans=scans, size=(1280, 720), points=28_800, sweep_s=0.1)
    calib = read_calibration(write_calibration_yaml(folder / "calib.yaml", truth))
    recording_s = scans * 0.1
    from fusionloc.tools.build_dataset import default_workers

    workers = default_workers()
    start = time.perf_counter()
    result = build_split([bag], folder / "dataset", BuildOptions("train", pose_topic="/odom", workers=workers),
                         calib, progress=False)
    wall = time.perf_counter() - start
    if result.frames != scans:
        raise RuntimeError(f"benchmark build wrote {result.frames} of {scans} frames ({result.skipped})")
    factor = recording_s / wall
    return BenchRow("build-dataset-realtime-factor", factor, None, "x realtime", None, ">= 20",
                    check(factor, ">=", 20.0))


def rows(quick: bool) -> list[BenchRow]:
    with tempfile.TemporaryDirectory(prefix="fusionloc-bench-dataset-") as tmp:
        folder = Path(tmp)
        return [_decode_row(folder, quick), _realtime_row(folder, quick)]
