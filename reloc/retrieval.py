"""Place retrieval, a baseline beside PoseNet: each query takes the pose of the database frame whose
image looks most alike.

An image's descriptor is its three colour channels in one of the colour encodings of
:func:`fusionloc.reloc.data.encode_colour` (default the normalised gradient), computed at the
database's stored image size, shrunk by area averaging to ``DESCRIPTOR_WH`` and flattened. A query
takes the pose of the database frame at the smallest Euclidean distance between descriptors.
Absolute pose regressors are known to behave much like such retrieval (Sattler et al.,
"Understanding the Limitations of CNN-based Absolute Camera Pose Regression", CVPR 2019), so its
error says how much of a recording's place its images carry. Its poses are those of the database's
frames, so it cannot be nearer than their spacing.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from fusionloc.dataset.layout import read_manifest
from fusionloc.reloc.data import FrameReader, check_colour_encoding, read_rgb

DESCRIPTOR_WH = (28, 16)  # descriptor image size (W, H): about a quarter of the demo's 114x64 per side
QUERY_CHUNK = 256  # query descriptors per distance matrix block


def descriptor(channels_hwc: NDArray[np.float32]) -> NDArray[np.float32]:
    """Descriptor (D,) of one image's encoded colour channels (H,W,3): shrunk to ``DESCRIPTOR_WH``, flattened."""
    return np.asarray(cv2.resize(channels_hwc, DESCRIPTOR_WH, interpolation=cv2.INTER_AREA), np.float32).ravel()


def split_descriptors(dataset: str | os.PathLike[str], split: str, size_wh: tuple[int, int] | None,
                      encoding: str) -> tuple[NDArray[np.float32], NDArray[np.float64], tuple[int, int]]:
    """(descriptors (N,D), T_world_cam (N,4,4), the image size used) of every frame of ``split``, in
    manifest order, each read at ``size_wh`` (None: the size of the split's first image)."""
    manifest = read_manifest(dataset, split)  # refuses an empty split
    if size_wh is None:
        height, width = read_rgb(Path(dataset) / manifest.rgb_paths[0]).shape[:2]
        size_wh = (width, height)
    reader = FrameReader(dataset, manifest, "rgb", size_wh, colour_encoding=encoding)
    return np.stack([descriptor(reader.load(i)) for i in range(len(reader))]), manifest.T_world_cam, size_wh


@dataclass(frozen=True)
class RetrievalIndex:
    """Descriptors (N,D) float32 of the database frames, their poses T_world_cam (N,4,4), the colour
    encoding and the image size (W, H) the descriptors were computed at."""

    descriptors: NDArray[np.float32]
    T_world_cam: NDArray[np.float64]
    encoding: str
    size_wh: tuple[int, int]

    @classmethod
    def from_split(cls, dataset: str | os.PathLike[str], split: str = "train",
                   encoding: str = "gradient") -> RetrievalIndex:
        descriptors, T_world_cam, size_wh = split_descriptors(dataset, split, None, check_colour_encoding(encoding))
        return cls(descriptors, T_world_cam, encoding, size_wh)

    def nearest(self, queries: NDArray[np.float32]) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
        """Index (M,) of each query's nearest database frame and its Euclidean distance (M,)."""
        db = self.descriptors.astype(np.float64)
        db_sq = np.einsum("ij,ij->i", db, db)
        index = np.empty(len(queries), np.intp)
        distance = np.empty(len(queries))
        for start in range(0, len(queries), QUERY_CHUNK):
            q = np.asarray(queries[start:start + QUERY_CHUNK], np.float64)
            d2 = np.einsum("ij,ij->i", q, q)[:, None] + db_sq[None, :] - 2.0 * q @ db.T  # ‖q − d‖²
            best = d2.argmin(axis=1)
            index[start:start + len(q)] = best
            distance[start:start + len(q)] = np.sqrt(np.maximum(d2[np.arange(len(q)), best], 0.0))
        return index, distance

    def query_split(self, dataset: str | os.PathLike[str], split: str
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(T_world_cam (M,4,4) retrieved, descriptor distance (M,)) for every frame of ``split``."""
        queries, _, _ = split_descriptors(dataset, split, self.size_wh, self.encoding)
        index, distance = self.nearest(queries)
        return self.T_world_cam[index], distance
