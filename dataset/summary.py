"""The paper's Table 1 for a dataset: frames per split and spatial extent of the camera positions."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from fusionloc.dataset.layout import read_dataset_yaml, read_manifest
from fusionloc.errors import DatasetError


def split_table(root: str | os.PathLike[str]) -> list[dict[str, object]]:
    """One row per split: name, frames, extent (x span, y span) in metres, skips per reason."""
    data = read_dataset_yaml(root)
    splits = data.get("splits")
    if not isinstance(splits, dict) or not splits:
        raise DatasetError(f"{Path(root) / 'dataset.yaml'}: field 'splits' lists no split")
    rows = []
    for name, info in splits.items():
        manifest = read_manifest(root, str(name))
        xy = manifest.T_world_cam[:, :2, 3]
        span = np.ptp(xy, axis=0)
        skipped = (info or {}).get("skipped", {}) if isinstance(info, dict) else {}
        rows.append({"split": str(name), "frames": len(manifest), "extent_m": (float(span[0]), float(span[1])),
                     "skipped": dict(skipped)})
    return rows


def format_summary(root: str | os.PathLike[str]) -> str:
    """Table 1 as text: ``split | frames | extent (m x m) | skipped``."""
    rows = split_table(root)
    width = max(5, *(len(r["split"]) for r in rows))  # type: ignore[arg-type]
    lines = [f"{'split':{width}}  {'frames':>7}  {'extent (m x m)':>16}  skipped",
             f"{'-' * width}  {'-' * 7}  {'-' * 16}  -------"]
    for r in rows:
        ex, ey = r["extent_m"]  # type: ignore[misc]
        skips = ", ".join(f"{k} {v}" for k, v in sorted(r["skipped"].items())) or "-"  # type: ignore[attr-defined]
        lines.append(f"{r['split']:{width}}  {r['frames']:>7}  {f'{ex:.1f} x {ey:.1f}':>16}  {skips}")
    return "\n".join(lines) + "\n"
