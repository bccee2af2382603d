"""Build one split of an RGB + range dataset from ROS bags (the engine behind ``build-dataset``).

Each bag is read once, as a stream in bag order (after a look at the first messages of the sensor
topics and all of ``/tf_static``). Scans and images are paired by header stamp as they arrive
(:mod:`fusionloc.dataset.associate`); in an uncompressed ROS1 bag they stream as references into
the file (with their stamps), so only the images and scans that make samples are ever read. A pair
waits until the pose track has passed its image stamp, then gets its pose (linear + SLERP at the
image stamp), a name, and goes to a render thread (or worker process) that decodes and resizes the
image and writes ``rgb/<n>.png`` and ``range/<n>.png``. Buffers hold about one association window
and old poses are pruned, so memory does not grow with the bag.

The split is written into ``OUT/.<split>.partial`` and renamed to ``OUT/<split>`` at the end, then
the manifest and ``dataset.yaml`` are written; ``resume`` continues a partial folder.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from fusionloc.atomic import atomic_path, replace_dir
from fusionloc.calib.camera import CameraModel
from fusionloc.calib.formats import Calibration
from fusionloc.calib.transforms import validate_transform
from fusionloc.dataset.bag_pass import BagPass, Written, settle
from fusionloc.dataset.bagread import Bag
from fusionloc.dataset.layout import format_dataset_yaml, format_manifest, manifest_path, read_dataset_yaml, rgb_relpath
from fusionloc.dataset.metadata import check_compatible, dataset_record, extent_m
from fusionloc.dataset.options import BuildOptions
from fusionloc.dataset.poses import PoseTrack
from fusionloc.dataset.probe import BagReport, open_stream
from fusionloc.dataset.render import RenderContext, Runner
from fusionloc.dataset.resume import prepare_partial
from fusionloc.dataset.tum import write_tum
from fusionloc.errors import DatasetError, OutputExistsError


@dataclass
class SplitResult:
    folder: Path
    frames: int
    skipped: dict[str, int]
    extent_m: tuple[float, float]


@dataclass(frozen=True)
class BagPlan:
    """The samples ``build-dataset`` makes from one bag, planned without writing them."""

    image_stamps_ns: NDArray[np.int64]  # (N,) image header stamp of each sample, in sample order
    T_world_cam: NDArray[np.float64]  # (N,4,4) the pose the dataset stores for it
    skipped: dict[str, int]

    @property
    def image_index(self) -> NDArray[np.int64]:
        """Sample -> index into ``image_stamps_ns`` (the identity: one stamp per sample)."""
        return np.arange(len(self.image_stamps_ns))


def plan_bag(path: str | os.PathLike[str], opts: BuildOptions, calib: Calibration,
             camera_file: CameraModel | None = None, tum_track: PoseTrack | None = None) -> BagPlan:
    """Stamps and stored poses of the samples of ``path``, by the same single pass as a build."""
    from tqdm import tqdm

    written = Written()
    with Bag(path) as bag, tqdm(disable=True) as quiet:
        report, camera, track, pose_source = open_stream(bag, opts, calib, camera_file, tum_track)
        BagPass(bag, opts, calib, camera, opts.size_wh or camera.size, report, track, pose_source, None, None,
                   written, set(), quiet).run()
    poses = np.stack(written.T_world_cam) if written.names else np.zeros((0, 4, 4))
    return BagPlan(np.asarray(written.stamps_ns, dtype=np.int64), poses, dict(report.skipped))


def build_split(bags: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str], opts: BuildOptions,
                calib: Calibration, *, calibration_source: str = "", camera_file: CameraModel | None = None,
                tum_track: PoseTrack | None = None, overwrite: bool = False, resume: bool = False,
                progress: bool = True) -> SplitResult:
    """Build ``OUT/<split>`` from ``bags``; see the module docstring for the layout and safety rules."""
    from tqdm import tqdm

    root = Path(out)
    final = root / opts.split
    if not opts.split or "/" in opts.split or opts.split.startswith("."):
        raise DatasetError(f"split name {opts.split!r}: expected a plain folder name")
    if (final.exists() or manifest_path(root, opts.split).exists()) and not overwrite:
        raise OutputExistsError(f"{final}: split {opts.split!r} exists (pass --overwrite to rebuild it)")
    validate_transform(calib.T_cam_lidar, "T_cam_lidar")
    existing = read_dataset_yaml(root) if (root / "dataset.yaml").is_file() else {}
    partial = root / f".{opts.split}.partial"
    written = Written()
    reports: list[BagReport] = []
    context: RenderContext | None = None
    camera: CameraModel | None = None
    size_wh = opts.size_wh
    runner = Runner(opts.workers)
    try:
        with tqdm(unit="frame", desc=f"build {opts.split}", disable=not progress) as bar:
            for path in bags:
                with Bag(path) as bag:
                    report, bag_camera, track, pose_source = open_stream(bag, opts, calib, camera_file, tum_track)
                    if camera is None:  # intrinsics and stored size come from the first bag
                        camera, size_wh = bag_camera, opts.size_wh or bag_camera.size
                        check_compatible(existing, calib, camera, size_wh, root, opts.split)
                        done = prepare_partial(partial, opts, bags, calib, resume)
                        context = RenderContext(partial, camera, calib.T_cam_lidar, size_wh, opts.range_mode,
                                                opts.densify, opts.png_compression, opts.pose_tolerance_ns,
                                                opts.max_pose_gap_ns, opts.max_bad_messages > 0)
                    elif bag_camera.size != camera.size or not np.allclose(bag_camera.K, camera.K):
                        raise DatasetError(f"{bag.path}: intrinsics differ from {bags[0]} (one split, one camera)")
                    assert context is not None and size_wh is not None
                    primary = report.lidar_topic if opts.sample_on == "lidar" else report.image_topic
                    bar.total = (bar.total or 0) + bag.message_count(primary)
                    bar.refresh()
                    BagPass(bag, opts, calib, camera, size_wh, report, track, pose_source, runner, context,
                               written, done, bar).run()
                reports.append(report)
            settle(runner.drain(), written, bar, opts.max_bad_messages)
    finally:
        runner.close()
    assert camera is not None and size_wh is not None
    skipped: Counter[str] = Counter()
    for report in reports:
        skipped.update(report.skipped)
    if not written.names:
        raise DatasetError(f"split {opts.split!r}: no sample was written (skipped: {dict(skipped) or 'none'})")
    poses = np.stack(written.T_world_cam)
    write_tum(partial / "poses.tum", np.asarray(written.stamps_ns, dtype=np.int64), poses,
              comment=f"fusionloc {opts.split}: camera optical frame in the world at image header stamps")
    span = extent_m(poses)
    record = dataset_record(existing, opts, calib, calibration_source, camera, reports, size_wh,
                            len(written.names), dict(skipped), span)
    _publish(partial, final, format_manifest([rgb_relpath(opts.split, n) for n in written.names], poses),
             format_dataset_yaml(record))
    return SplitResult(final, len(written.names), dict(skipped), span)


def _publish(partial: Path, final: Path, manifest: str, dataset_yaml: str) -> None:
    """The finished split goes live: its manifest and the new ``dataset.yaml`` are written beside their
    targets first (a full disk fails here, with the partial folder kept for ``--resume``), then the
    split folder, ``dataset.yaml`` and the manifest are renamed into place."""
    root, split = final.parent, final.name
    with atomic_path(manifest_path(root, split)) as manifest_tmp, atomic_path(root / "dataset.yaml") as yaml_tmp:
        manifest_tmp.write_text(manifest, encoding="utf-8")
        yaml_tmp.write_text(dataset_yaml, encoding="utf-8")
        (partial / "build.yaml").unlink()
        replace_dir(partial, final)
