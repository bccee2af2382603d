"""In-memory recordings for the calibration: LiDAR scans, camera images, intrinsics.

Loaders (``fusionloc.dataset.recording``) fill these from bags or KITTI folders; the solvers only
see arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.lidar_edges import rings_from_elevation, rings_from_scan_order
from fusionloc.calib.transforms import check_shape
from fusionloc.errors import InputError


@dataclass(frozen=True)
class LidarScan:
    """One scan: ``points_lidar`` (N,3) metres, ``rings`` (N,) laser index, stamp in ns, and where
    the scan was moved to another instant (``fusionloc.dataset.scan_motion``) the sensor's origin
    when each point was measured, ``origins_lidar`` (N,3) in the same frame (None: the frame's origin),
    and the return intensity (N,) when the recording has one (any unit: a PointCloud2 ``intensity``
    field, KITTI's reflectance)."""

    stamp_ns: int
    points_lidar: NDArray[np.float64]
    rings: NDArray[np.int64]
    origins_lidar: NDArray[np.float32] | None = None
    intensity: NDArray[np.float32] | None = None

    @classmethod
    def build(cls, stamp_ns: int, points_lidar: NDArray[np.float64], rings: NDArray[np.int64] | None = None,
              *, intensity: NDArray[np.generic] | None = None, scan_ordered: bool = False,
              source: str = "scan") -> LidarScan:
        """Checked scan; rings from the scan order or the elevation angles when not given."""
        P = check_shape(points_lidar, (None, 3), f"{source} points")
        if len(P) == 0:
            raise InputError(f"{source}: the scan is empty")
        if not np.all(np.isfinite(P)):
            raise InputError(f"{source}: {int((~np.isfinite(P).all(axis=1)).sum())} points are NaN or inf")
        if rings is None:
            ring = rings_from_scan_order(P) if scan_ordered else rings_from_elevation(P)
        else:
            ring = np.asarray(rings).astype(np.int64)
            if ring.shape != (len(P),):
                raise InputError(f"{source} ring: expected shape ({len(P)},), got {ring.shape}")
        values = None
        if intensity is not None:
            values = np.asarray(intensity, dtype=np.float32)
            if values.shape != (len(P),):
                raise InputError(f"{source} intensity: expected shape ({len(P)},), got {values.shape}")
            if not np.all(np.isfinite(values)):
                raise InputError(f"{source} intensity: {int((~np.isfinite(values)).sum())} values are NaN or inf")
        return cls(int(stamp_ns), P, ring, None, values)


@dataclass(frozen=True)
class CameraImage:
    """One image: RGB (H,W,3) uint8 and its stamp in ns."""

    stamp_ns: int
    image_rgb: NDArray[np.uint8]


@dataclass
class Recording:
    """Scans and images of one recording, the camera's intrinsics, an optional initial extrinsic."""

    scans: list[LidarScan]
    images: list[CameraImage]
    camera: CameraModel
    T_cam_lidar_init: NDArray[np.float64] | None = None
    source: str = "recording"
    notes: dict[str, str] = field(default_factory=dict)

    def check(self) -> None:
        """Raise :class:`InputError` for an empty recording or images that do not match the intrinsics."""
        if not self.scans:
            raise InputError(f"{self.source}: no LiDAR scans")
        if not self.images:
            raise InputError(f"{self.source}: no camera images")
        w, h = self.camera.size
        for img in self.images:
            ih, iw = img.image_rgb.shape[:2]
            if (iw, ih) != (w, h):
                raise InputError(f"{self.source}: image at {img.stamp_ns} ns is {iw}x{ih} but the intrinsics "
                                 f"are for {w}x{h}")
