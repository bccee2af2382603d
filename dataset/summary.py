"""The paper's Table 1 for a dataset: frames per split and spatial extent of the camera positions."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from fusionloc.dataset.layout import read_dataset_yaml, read_manifest
from fusionloc.dataset.metadata import extent_m
from fusionloc.errors import DatasetError


@dataclass(frozen=True)
class SplitRow:
    """One split of Table 1: frames, extent (x span, y span) of the camera positions in metres, skips."""

    split: str
    frames: int
    extent_m: tuple[float, float]
    skipped: dict[str, int]


def split_table(root: str | os.PathLike[str]) -> list[SplitRow]:
    """One row per split listed in ``dataset.yaml``."""
    data = read_dataset_yaml(root)
    splits = data.get("splits")
    if not isinstance(splits, dict) or not splits:
        raise DatasetError(f"{Path(root) / 'dataset.yaml'}: field 'splits' lists no split")
    rows = []
    for name, info in splits.items():
        manifest = read_manifest(root, str(name))
        skipped = (info or {}).get("skipped") or {} if isinstance(info, dict) else {}
        if not (isinstance(skipped, dict) and all(type(v) is int for v in skipped.values())):
            raise DatasetError(f"{Path(root) / 'dataset.yaml'}: field 'splits.{name}.skipped' is {skipped!r}, "
                               "expected counts per reason")
        rows.append(SplitRow(str(name), len(manifest), extent_m(manifest.T_world_cam),
                             {str(k): v for k, v in skipped.items()}))
    return rows


def format_summary(root: str | os.PathLike[str]) -> str:
    """Table 1 as text: ``split | frames | extent (m x m) | skipped``."""
    rows = split_table(root)
    width = max(5, *(len(r.split) for r in rows))
    lines = [f"{'split':{width}}  {'frames':>7}  {'extent (m x m)':>16}  skipped",
             f"{'-' * width}  {'-' * 7}  {'-' * 16}  -------"]
    for r in rows:
        ex, ey = r.extent_m
        skips = ", ".join(f"{k} {v}" for k, v in sorted(r.skipped.items())) or "-"
        lines.append(f"{r.split:{width}}  {r.frames:>7}  {f'{ex:.1f} x {ey:.1f}':>16}  {skips}")
    return "\n".join(lines) + "\n"
