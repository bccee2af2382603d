"""ROS bags to RGB + range datasets: bag reading, decoding, association, poses, range rendering,
the dataset layout and its metadata.

Public API (each name lives in the module given, and is imported from it on first use)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fusionloc.exports import lazy_exports

if TYPE_CHECKING:
    from fusionloc.dataset.bagread import Bag
    from fusionloc.dataset.bagwrite import BagWriter
    from fusionloc.dataset.build import build_split, plan_bag
    from fusionloc.dataset.layout import Manifest, read_dataset_yaml, read_manifest
    from fusionloc.dataset.options import BuildOptions
    from fusionloc.dataset.recording import InputOptions, load_recording
    from fusionloc.dataset.tum import read_tum, write_tum

__all__, __getattr__ = lazy_exports(__name__, {
    "Bag": "bagread", "BagWriter": "bagwrite", "build_split": "build", "plan_bag": "build",
    "Manifest": "layout", "read_dataset_yaml": "layout", "read_manifest": "layout",
    "BuildOptions": "options", "InputOptions": "recording", "load_recording": "recording",
    "read_tum": "tum", "write_tum": "tum",
})
