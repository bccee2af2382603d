"""The options that decide a split's content (saved in ``dataset.yaml`` and checked on ``--resume``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from fusionloc.calib.projection import RangeMode
from fusionloc.dataset.associate import SampleOn

DEFAULT_SIZE_WH = (455, 256)  # the paper's resize before the 224 crop


@dataclass(frozen=True)
class BuildOptions:
    """Everything that decides a split's content (saved in ``dataset.yaml``)."""

    split: str
    size_wh: tuple[int, int] | None = DEFAULT_SIZE_WH  # None = the camera's full resolution
    lidar_topic: str | None = None
    image_topic: str | None = None
    camera_info_topic: str | None = None
    pose_topic: str | None = None
    pose_parent: str | None = None
    pose_child: str | None = None
    poses_tum: str | None = None
    pose_frame: str | None = None  # the frame a TUM track or PoseStamped gives (default: the LiDAR frame)
    sample_on: SampleOn = "lidar"
    sync_tolerance_ns: int | None = None  # None = half the scan period
    pose_tolerance_ns: int = 50_000_000
    max_pose_gap_ns: int = 500_000_000
    range_mode: RangeMode = "euclidean"
    deskew: bool = False
    densify: bool = False
    png_compression: int = 1
    max_bad_messages: int = 0  # malformed scans, images or poses skipped per bag; more fail the build
    workers: int = 0  # render processes beside the reading one; 0 = render threads in this process


def options_record(opts: BuildOptions) -> dict[str, Any]:
    data = asdict(opts)
    data["size_wh"] = list(opts.size_wh) if opts.size_wh else None
    data.pop("workers")
    return data
