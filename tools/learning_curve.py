"""``learning-curve``: how the errors fall with the number of training frames and the input size.

For every point (training frames, input size, seed) it trains the demo preset's recipe (rgb and
rgbd, ``tools/demo.py``) on that many frames spread evenly over DATASET's train split, writes
Table 2 on val and the test splits (``eval-reloc --table --sigma-from val --range-only --odometry``:
the raw, filter, odometry and consensus rows, on colour and on range alone) and keeps
the CPU minutes the two trainings took. A point already trained in OUT is not retrained and one
already evaluated is read back, so an interrupted curve continues where it stopped. Writes
``OUT/curve.csv`` (one row per point, channels and split), ``OUT/curve.md`` (medians over seeds,
and where a power law through the largest sizes would reach the preset's target for Proposed) and
``OUT/curve_<input>.png``; with several input sizes also ``OUT/curve_inputs.png`` (the errors
against the training CPU minutes, a line per input size). With ``--merge`` the rows of an earlier
run in OUT (another input size, from a dataset stored at that size) join this run's.
"""

from __future__ import annotations

import argparse
import csv
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from fusionloc.reloc.table2 import table_systems
from fusionloc.tools.cli import add_verbose, non_negative_int, run_main, size_wxh
from fusionloc.tools.demo import PRESETS, Demo, train_argv

ROWS = table_systems(range_only=True, odometry=True, mapped=False)  # the rows of Table 2 each point reports
CROSSING_FIT_POINTS = 3  # the largest sizes the power law of the crossing is fitted through
CROSSING_MAX_FACTOR = 100  # a crossing beyond this many times the largest size is not extrapolated
PLOTTED = ("PoseNet", "Proposed", "Proposed, range only + odometry", "PoseNet+Depth, range only + consensus",
           "PoseNet+Depth, range only + offline consensus")
COMPARED = ("Proposed", "PoseNet+Depth, range only + consensus")  # across input sizes, against CPU minutes
MEASURED = ["translation_median_m", "rotation_median_deg", "train_cpu_min", "train_wall_min"]  # floats of a row
FIELDS = ["frames", "input", "seed", "method", "split", *MEASURED]


@dataclass(frozen=True)
class InputSize:
    """Images resized to ``resize`` (W x H), then cropped to ``crop`` px squares."""

    resize: str
    crop: int

    @property
    def name(self) -> str:
        return f"{self.resize}-c{self.crop}"


def input_sizes(text: str) -> list[InputSize]:
    """``114x64:64,228x128:128`` -> input sizes (resize ``WxH``, crop)."""
    sizes = []
    for item in text.split(","):
        resize, _, crop_text = item.partition(":")
        width, height = size_wxh(resize)
        crop = non_negative_int(crop_text)
        if not 64 <= crop <= min(width, height):
            raise argparse.ArgumentTypeError(f"expected WxH:CROP with 64 <= CROP <= min(W, H), got {item!r}")
        sizes.append(InputSize(f"{width}x{height}", crop))
    return sizes


def int_list(text: str) -> list[int]:
    """``100,200,400`` -> [100, 200, 400] (each >= 0)."""
    return [non_negative_int(v) for v in text.split(",")]


def table_complete(table: Path, splits: list[str]) -> bool:
    """Whether ``table`` (an ``eval-reloc --table`` output) holds every row of ROWS on every split; a
    table written without the odometry lacks its sections and is evaluated again."""
    from fusionloc.config import read_yaml_mapping

    for query in {system.query for system in ROWS}:
        for split in splits:
            path = table / f"{split}_{query}" / "metrics.yaml"
            if not path.is_file() or not {s.source for s in ROWS if s.query == query} <= set(read_yaml_mapping(path)):
                return False
    return True


def evaluate_point(demo: Demo, dataset: str, frames: int, size: InputSize, seed: int,
                   splits: list[str]) -> list[dict[str, object]]:
    """Train rgb and rgbd for one point (unless OUT holds its Table 2 already) and return its rows."""
    from fusionloc.atomic import write_text_atomic
    from fusionloc.config import read_yaml_mapping

    point = f"f{frames}_{size.name}_s{seed}"
    table = demo.out / point / "table2"
    timing_file = demo.out / point / "train_minutes.csv"
    if not timing_file.is_file():
        trainings = demo.run_together([(f"{point}: train {channels}", train_argv(
            demo.config, channels, dataset, demo.path(point, f"run_{channels}"), resize=size.resize,
            crop=size.crop, frames=frames, seed=seed)) for channels in ("rgb", "rgbd")])
        cpu_s = sum(step.cpu_seconds for step in trainings)
        wall_s = max(step.seconds for step in trainings)  # the two trained at the same time
        write_text_atomic(timing_file, f"cpu_min,wall_min\n{cpu_s / 60:.3f},{wall_s / 60:.3f}\n")
    if not table_complete(table, splits):
        demo.run(f"{point}: Table 2", [
            "eval-reloc", "--table", demo.path(point, "run_rgb"), demo.path(point, "run_rgbd"), "--splits", *splits,
            "--sigma-from", "val", "--particles", str(demo.config.particles), "--range-only", "--odometry",
            "-o", str(table),
            "--overwrite"])
    cpu_min, wall_min = (float(v) for v in timing_file.read_text(encoding="utf-8").splitlines()[1].split(","))
    rows = []
    for system in ROWS:
        for split in splits:
            m = read_yaml_mapping(table / f"{split}_{system.query}" / "metrics.yaml")[system.source]
            rows.append({"frames": frames, "input": size.name, "seed": seed, "method": system.name, "split": split,
                         "translation_median_m": float(m["translation_median_m"]),
                         "rotation_median_deg": float(m["rotation_median_deg"]),
                         "train_cpu_min": cpu_min, "train_wall_min": wall_min})
    return rows


def summary_lines(rows: list[dict[str, object]], splits: list[str]) -> list[str]:
    """Markdown table: per input size, frames and method, the median over seeds of each split's
    median translation / rotation error and the mean CPU minutes of a point's two trainings."""
    lines = ["| input | frames | method | " + " | ".join(f"{s} (m / °)" for s in splits)
             + " | seeds | train CPU min |", "|---|---:|---|" + "---:|" * (len(splits) + 2)]
    keys = sorted({(str(r["input"]), int(r["frames"]), str(r["method"])) for r in rows},  # type: ignore[call-overload]
                  key=lambda k: (k[0], k[1], [row.name for row in ROWS].index(k[2])))
    for size, frames, method in keys:
        mine = [r for r in rows if (r["input"], r["frames"], r["method"]) == (size, frames, method)]
        cells = []
        for split in splits:
            t = [float(r["translation_median_m"]) for r in mine if r["split"] == split]  # type: ignore[arg-type]
            q = [float(r["rotation_median_deg"]) for r in mine if r["split"] == split]  # type: ignore[arg-type]
            cells.append(f"{np.median(t):.2f} / {np.median(q):.2f}")
        seeds = sorted({int(r["seed"]) for r in mine})  # type: ignore[call-overload]
        cpu = np.mean([float(r["train_cpu_min"]) for r in mine])  # type: ignore[arg-type]
        lines.append(f"| {size} | {frames} | {method} | " + " | ".join(cells)
                     + f" | {','.join(map(str, seeds))} | {cpu:.1f} |")
    return lines


def power_law_crossing(frames: NDArray[np.float64], median_m: NDArray[np.float64],
                       target_m: float) -> tuple[float, float]:
    """Least-squares power law ``e = a * N^b`` through (frames, median error) in log-log; returns (the
    factor per doubling of the frames ``2^b``, the frames ``N = (target / a)^(1/b)`` where it reaches
    ``target_m``; inf when the error does not fall)."""
    b, log_a = np.polyfit(np.log(frames), np.log(median_m), 1)
    crossing = float(np.exp((np.log(target_m) - log_a) / b)) if b < 0 else float("inf")
    return float(2.0 ** b), crossing


def size_frames(rows: list[dict[str, object]], size: str) -> NDArray[np.float64]:
    """The training sizes (frames, ascending) of input size ``size``."""
    return np.array(sorted({int(r["frames"]) for r in rows if r["input"] == size}),  # type: ignore[call-overload]
                    dtype=np.float64)


def cpu_minutes(rows: list[dict[str, object]], size: str, frames: NDArray[np.float64]) -> NDArray[np.float64]:
    """The mean over seeds of a point's training CPU minutes (two trainings) at each of ``frames``."""
    return np.array([np.mean([float(r["train_cpu_min"]) for r in rows  # type: ignore[arg-type]
                              if r["input"] == size and r["frames"] == f]) for f in frames])


def median_curve(rows: list[dict[str, object]], size: str, method: str, split: str,
                 frames: NDArray[np.float64]) -> NDArray[np.float64]:
    """The median over seeds of ``method``'s median translation error (m) on ``split`` at each of
    ``frames`` (NaN where a size has no row)."""
    return np.array([np.median([float(r["translation_median_m"]) for r in rows  # type: ignore[arg-type]
                                if (r["input"], r["method"], r["split"], r["frames"]) == (size, method, split, f)]
                               or [np.nan]) for f in frames])


def crossing_lines(rows: list[dict[str, object]], splits: list[str], target_m: float,
                   fit_points: int = CROSSING_FIT_POINTS) -> list[str]:
    """Markdown table: for each input size, plotted method and split, the power law through the
    ``fit_points`` largest training sizes (median over seeds) and where it would reach ``target_m``,
    in frames and in training CPU hours (CPU minutes per frame of the largest point, times the frames:
    the recipe's epochs are fixed, so a training's cost grows with its frames)."""
    lines = [f"Where the median error would reach {target_m:g} m: a power law through the {fit_points} largest "
             "sizes (median over seeds), extrapolated.", "",
             "| input | method | split | error at the largest size (m) | factor per doubling | frames | "
             "train CPU hours |", "|---|---|---|---:|---:|---:|---:|"]
    for size in sorted({str(r["input"]) for r in rows}):
        frames = size_frames(rows, size)[-fit_points:]
        if len(frames) < 2:
            continue
        cpu_h_per_frame = float(cpu_minutes(rows, size, frames[-1:])[0]) / 60.0 / frames[-1]
        for method in PLOTTED:
            for split in splits:
                median = median_curve(rows, size, method, split, frames)
                factor, crossing = power_law_crossing(frames, median, target_m)
                if median[-1] <= target_m:
                    where = f"reached ({median[-1]:.2f} m)", "–"
                elif not np.isfinite(crossing):
                    where = "not falling", "–"
                elif crossing <= frames[-1]:  # the points scatter about the law
                    where = f"not at the largest size (the law: {crossing:,.0f})", "–"
                elif crossing > CROSSING_MAX_FACTOR * frames[-1]:
                    where = f"> {CROSSING_MAX_FACTOR}× the largest size", "–"
                else:
                    where = f"{crossing:,.0f}", f"{crossing * cpu_h_per_frame:,.1f}"
                lines.append(f"| {size} | {method} | {split} | {median[-1]:.2f} | {factor:.2f} | {where[0]} "
                             f"| {where[1]} |")
    return lines


def curve_markdown(rows: list[dict[str, object]], splits: list[str], target_m: float) -> str:
    """``curve.md``: the medians over seeds, then where the target would be reached."""
    return "\n".join(summary_lines(rows, splits) + [""] + crossing_lines(rows, splits, target_m)) + "\n"


def write_outputs(out: Path, rows: list[dict[str, object]], splits: list[str], target_m: float) -> None:
    from fusionloc.atomic import write_text_atomic
    from fusionloc.reloc.plots import plot_learning_curve

    table = io.StringIO(newline="")
    writer = csv.DictWriter(table, fieldnames=FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(out / "curve.csv", table.getvalue())
    write_text_atomic(out / "curve.md", curve_markdown(rows, splits, target_m))
    sizes = sorted({str(r["input"]) for r in rows})
    by_cost = {}
    for size in sizes:
        frames = size_frames(rows, size)
        curves = {(method, split): (frames, median_curve(rows, size, method, split, frames))
                  for method in PLOTTED for split in splits}
        plot_learning_curve(out / f"curve_{size}.png", curves, f"input {size}, median over seeds", target_m=target_m)
        cpu_min = cpu_minutes(rows, size, frames)
        by_cost.update({(f"{method}, {size}", split): (cpu_min, curves[method, split][1])
                        for method in COMPARED for split in splits})
    if len(sizes) > 1:
        plot_learning_curve(out / "curve_inputs.png", by_cost, "by input size, against the training cost "
                            "(median over seeds)", "training CPU minutes (two trainings)", target_m)


def merged_rows(out: Path, points: list[tuple[int, InputSize, int]]) -> list[dict[str, object]]:
    """The rows of ``OUT/curve.csv`` (an earlier run: another input size, or another dataset) whose
    points are not among ``points``, typed as :func:`evaluate_point` returns them."""
    path = out / "curve.csv"
    if not path.is_file():
        return []
    from fusionloc.errors import InputError

    ours = {(frames, size.name, seed) for frames, size, seed in points}
    kept = []
    with path.open(newline="", encoding="utf-8") as stream:
        for line, row in enumerate(csv.DictReader(stream), 2):
            try:
                typed: dict[str, object] = {**row, "frames": int(row["frames"]), "seed": int(row["seed"])}
                typed.update({k: float(row[k]) for k in MEASURED})
            except (KeyError, TypeError, ValueError) as err:
                raise InputError(f"{path} line {line}: expected the columns {', '.join(FIELDS)} (frames and seed "
                                 f"integers, {', '.join(MEASURED)} numbers), got {err!r}") from err
            if (typed["frames"], row["input"], typed["seed"]) not in ours:
                kept.append(typed)
    return kept


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="learning-curve", description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path, help="dataset folder with train, val and the test splits")
    parser.add_argument("-o", "--out", type=Path, required=True, help="output folder (points, curve.csv/.md/.png)")
    parser.add_argument("--frames", type=int_list, required=True,
                        help="training frames of each point, e.g. 100,200,400,800 (0 = the whole split)")
    parser.add_argument("--inputs", type=input_sizes, default=None, metavar="WxH:CROP,...",
                        help="input sizes (default: the preset's resize and crop)")
    parser.add_argument("--seeds", type=int_list, default=[0], help="training seeds (default 0)")
    parser.add_argument("--splits", nargs="+", default=["val", "test1", "test2"],
                        help="splits of Table 2; val sets the filter (default val test1 test2)")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="demo", help="recipe (default demo)")
    parser.add_argument("--merge", action="store_true", help="keep the rows of OUT/curve.csv of other points "
                        "(an earlier run's input sizes, stored as another dataset) in the table and the plots")
    add_verbose(parser)
    return parser


def run(args: argparse.Namespace) -> int:
    from fusionloc.errors import InputError

    if "val" not in args.splits:
        raise InputError("--splits: val must be one of them (it sets the filter's sigmas)")
    if not (args.dataset / "dataset.yaml").is_file():
        raise InputError(f"{args.dataset}: not a dataset folder (no dataset.yaml)")
    config = PRESETS[args.preset]
    sizes = args.inputs or [InputSize(config.dataset_size, config.crop)]
    points = [(f, s, seed) for s in sizes for f in args.frames for seed in args.seeds]
    rows = merged_rows(args.out, points) if args.merge else []
    args.out.mkdir(parents=True, exist_ok=True)
    demo = Demo(args.out, config)
    for k, (frames, size, seed) in enumerate(points, 1):
        print(f"\n## point {k} of {len(points)}: {frames or 'all'} frames, input {size.name}, seed {seed}",
              flush=True)
        rows += evaluate_point(demo, str(args.dataset), frames, size, seed, args.splits)
        write_outputs(args.out, rows, args.splits, config.proposed_target_m)
    print(curve_markdown(rows, args.splits, config.proposed_target_m), end="")
    print(f"wrote {args.out / 'curve.md'}, curve.csv and the curves (png)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
