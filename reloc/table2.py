"""Table 2 of Jo et al. 2019: median pose errors of the four systems on each test split; beside them
the rgbd network queried on its range channel alone (``--range-only``) or on its range channel where
the image is unlike the training season (``--gated``), the filters driven by LiDAR
odometry and the odometry consensus of the CNN poses (``--odometry``), the retrieval baseline
(``--retrieval``) and, with a LiDAR map, the rows "Proposed + map" and "+ ICP"."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from fusionloc.errors import FilterError


@dataclass(frozen=True)
class System:
    """One row of Table 2: the network's input channels, whether the particle filter runs, the
    evaluation section its errors come from ('raw', 'pf', 'odom', 'cons', 'offline', or with a map 'map'
    and 'icp') and whether the rgbd network is queried on range alone or gated by appearance."""

    name: str
    channels: str
    pf: bool
    section: str = ""
    range_only: bool = False
    gated: bool = False

    @property
    def source(self) -> str:
        return self.section or ("pf" if self.pf else "raw")

    @property
    def query(self) -> str:
        return query_name(self.channels, self.range_only, self.gated)


def query_name(channels: str, range_only: bool, gated: bool = False) -> str:
    """The network and its input: 'rgb', 'rgbd', 'rgbd-range' or 'rgbd-gated' (the name of its
    evaluation folders)."""
    return f"{channels}-range" if range_only else f"{channels}-gated" if gated else channels


SYSTEMS = (
    System("PoseNet", "rgb", False),
    System("PoseNet+Depth", "rgbd", False),
    System("PoseNet+PF", "rgb", True),
    System("Proposed", "rgbd", True),
)
# beside the paper's rows, the rgbd network queried on range alone (eval-reloc --table ... --range-only)
RANGE_SYSTEMS = (
    System("PoseNet+Depth, range only", "rgbd", False, range_only=True),
    System("Proposed, range only", "rgbd", True, range_only=True),
)
# the filters predicting with LiDAR odometry instead of constant velocity (eval-reloc --table ... --odometry)
ODOMETRY_SYSTEMS = (
    System("PoseNet+PF + odometry", "rgb", True, "odom"),
    System("Proposed + odometry", "rgbd", True, "odom"),
)
RANGE_ODOMETRY_SYSTEMS = (System("Proposed, range only + odometry", "rgbd", True, "odom", range_only=True),)
# the odometry consensus of the CNN poses instead of the filter (fusionloc.reloc.consensus)
CONSENSUS_SYSTEMS = (
    System("PoseNet + consensus", "rgb", False, "cons"),
    System("PoseNet+Depth + consensus", "rgbd", False, "cons"),
)
RANGE_CONSENSUS_SYSTEMS = (System("PoseNet+Depth, range only + consensus", "rgbd", False, "cons", range_only=True),
                           System("PoseNet+Depth, range only + offline consensus", "rgbd", False, "offline",
                                  range_only=True))
# the rgbd network with its colour where the image looks like the training season and on range alone
# elsewhere (eval-reloc --table ... --gated; fusionloc.reloc.appearance)
GATED_SYSTEMS = (
    System("PoseNet+Depth, gated", "rgbd", False, gated=True),
    System("Proposed, gated", "rgbd", True, gated=True),
)
GATED_ODOMETRY_SYSTEMS = (System("Proposed, gated + odometry", "rgbd", True, "odom", gated=True),
                          System("PoseNet+Depth, gated + consensus", "rgbd", False, "cons", gated=True),
                          System("PoseNet+Depth, gated + offline consensus", "rgbd", False, "offline", gated=True))
# the pose of the training frame whose image looks most alike (eval-reloc --table ... --retrieval;
# fusionloc.reloc.retrieval): a baseline that says how much of the place the images carry
RETRIEVAL_SYSTEMS = (System("Retrieval (nearest training image)", "retrieval", False),)
MAP_ODOMETRY_NOTE = "The filter of the map rows predicts with LiDAR odometry (--odometry)."
# and with a LiDAR map of the training split (eval-reloc --table ... --map MAP)
MAP_SYSTEMS = (
    System("Proposed + map", "rgbd", True, "map"),
    System("+ ICP", "rgbd", True, "icp"),
)
OPTIONAL_SYSTEMS = (RANGE_SYSTEMS + ODOMETRY_SYSTEMS + RANGE_ODOMETRY_SYSTEMS + CONSENSUS_SYSTEMS
                    + RANGE_CONSENSUS_SYSTEMS + GATED_SYSTEMS + GATED_ODOMETRY_SYSTEMS + RETRIEVAL_SYSTEMS
                    + MAP_SYSTEMS)


def table_systems(*, range_only: bool, odometry: bool, mapped: bool, gated: bool = False,
                  retrieval: bool = False) -> tuple[System, ...]:
    """The rows of a table with these options, in the order they are printed."""
    chosen = set(SYSTEMS)
    chosen |= set(RANGE_SYSTEMS) if range_only else set()
    chosen |= set(ODOMETRY_SYSTEMS + CONSENSUS_SYSTEMS) if odometry else set()
    chosen |= set(RANGE_ODOMETRY_SYSTEMS + RANGE_CONSENSUS_SYSTEMS) if range_only and odometry else set()
    chosen |= set(GATED_SYSTEMS) if gated else set()
    chosen |= set(GATED_ODOMETRY_SYSTEMS) if gated and odometry else set()
    chosen |= set(RETRIEVAL_SYSTEMS) if retrieval else set()
    chosen |= set(MAP_SYSTEMS) if mapped else set()
    return tuple(s for s in SYSTEMS + OPTIONAL_SYSTEMS if s in chosen)

# results[system name][split] = (translation median (m), rotation median (deg))
Results = Mapping[str, Mapping[str, tuple[float, float]]]


def _cell(value: float, digits: int) -> str:
    return "-" if not math.isfinite(value) else f"{value:.{digits}f}"


def format_table2(results: Results, splits: Sequence[str], notes: Sequence[str] = ()) -> str:
    """Markdown table: one row per system, columns Error XYZ (m) and Error Q (deg) per split; then ``notes``."""
    if not splits:
        raise FilterError("splits: need at least one split")
    systems = SYSTEMS + tuple(s for s in OPTIONAL_SYSTEMS if s.name in results)
    missing = [(s.name, split) for s in systems for split in splits if split not in results.get(s.name, {})]
    if missing:
        raise FilterError(f"table 2: no result for {missing[0][0]} on split {missing[0][1]!r}")
    head = ["Method"] + [f"{split} Error XYZ (m)" for split in splits] + [f"{split} Error Q (deg)" for split in splits]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (2 * len(splits))) + "|"]
    for system in systems:
        row = results[system.name]
        cells = [_cell(row[s][0], 3) for s in splits] + [_cell(row[s][1], 2) for s in splits]
        lines.append("| " + " | ".join([system.name, *cells]) + " |")
    return "\n".join([*lines, *(["", *notes] if notes else [])]) + "\n"
