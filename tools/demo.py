"""``make demo``: the whole pipeline on the simulated rig, with a report.

Runs, as a user would, the console programs of the toolkit: a target sweep → ``calib-lidar-cam``
(error against the simulator's truth), three drives (train / test1 autumn / test2 winter) →
``build-dataset`` with the *estimated* calibration (Table 1) → ``build-map`` of the train split →
``train-reloc`` rgb and rgbd → ``eval-reloc --table --map`` (Table 2 with the map rows) →
``relocalize`` (with and without ``--map``) on the test1 recording, and writes
``OUT/report.md`` with the tables, pictures and the exact commands. Every split drives whole loops
of the campus (both lanes and the U-turns). Sizes come from a preset (``demo``, about 15 minutes on
2 CPU cores, docs/benchmarks.md; ``reproduce``, the same recipe on 4 training loops of 3 200 images
(the demo: 1 loop of 400) with one learning-curve point; ``tiny``, the CI smoke test); they are
not the paper's setting, and the report says so.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import re
import resource
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from fusionloc.errors import FusionlocError
from fusionloc.tools.cli import add_verbose, non_negative_int, run_main

DRIVE_SEEDS = {"train": 1, "test1": 2, "test2": 3, "val": 4}
# the simulator's condition of each split: val is a second drive in the training season
DRIVE_CONDITIONS = {"train": "train", "val": "train", "test1": "test1", "test2": "test2"}


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of one demo run (everything else is each tool's default)."""

    sweep_poses: int = 12
    sweep_resolution: str = "1280x720"
    sweep_camera_hz: float = 3.0
    # every split drives the same route, its number of loops of the avenue (both lanes, the U-turns), with
    # its number of camera images spread over the drive
    drive_images: dict[str, int] = field(default_factory=lambda: {"train": 400, "val": 150, "test1": 150,
                                                                  "test2": 150})
    drive_loops: dict[str, float] = field(default_factory=lambda: dict.fromkeys(DRIVE_SEEDS, 1.0))
    drive_resolution: str = "480x270"
    dataset_size: str = "114x64"
    crop: int = 64
    epochs: int = 64
    lr: float = 1e-3
    lr_schedule: str = "cosine"
    beta: float = 20.0          # PoseNet's quaternion weight; 500 (the paper's) starves the positions on loops
    color_jitter: float = 0.0   # both networks; at 0.8 most networks stayed at the mean pose on loops
    rgb_dropout: float = 0.5    # rgbd only: samples seen with range alone
    range_encoding: str = "metres"  # rgbd only; metres-filled was no better over seeds (docs/benchmarks.md)
    # both networks (reloc/data.py, encode_colour): the illumination-invariant image's gradient, where the sun's
    # direction does not turn the networks around (docs/benchmarks.md)
    colour_encoding: str = "invariant"
    batch_size: int = 16
    # PyTorch threads of each training; the rgb and rgbd networks train at the same time, one thread each
    # (1.6x faster on 2 cores than one after the other with two threads). Training is bit-identical
    # only for the same thread count.
    threads: int = 1
    particles: int = 1000
    world_seed: int = 7
    extrinsic_seed: int = 3
    curve_frames: int = 0       # > 0: also one learning-curve point, the recipe on this many training frames
    proposed_target_m: float = 5.0  # the target for Proposed's median error on each test split (absolute)


PRESETS = {
    "demo": DemoConfig(),
    # make reproduce: the recipe at a larger scale, with one learning-curve point (docs/benchmarks.md)
    # (4 training loops: lower val errors than 2, 47.7 minutes on world 7, docs/benchmarks.md)
    "reproduce": DemoConfig(drive_images={"train": 3200, "val": 300, "test1": 300, "test2": 300},
                            drive_loops={"train": 4.0, "val": 1.0, "test1": 1.0, "test2": 1.0}, epochs=32,
                            curve_frames=400, proposed_target_m=1.5),
    "tiny": DemoConfig(sweep_poses=4, sweep_resolution="640x360",
                       drive_images={"train": 24, "val": 12, "test1": 12, "test2": 12},
                       drive_loops=dict.fromkeys(DRIVE_SEEDS, 0.1),
                       drive_resolution="320x180",
                       dataset_size="114x64", crop=64, epochs=1, batch_size=8, particles=200),
}


@dataclass
class StepLog:
    title: str
    command: str
    seconds: float
    cpu_seconds: float   # user + system time of the step's processes
    together: bool = False  # ran at the same time as the steps next to it that have this set


def children_cpu_seconds() -> float:
    """User + system CPU time of this process's finished child processes."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


class Demo:
    """Runs the steps in order, echoing each command and keeping what the report needs."""

    def __init__(self, out: Path, config: DemoConfig) -> None:
        self.out = out
        self.config = config
        self.steps: list[StepLog] = []
        self.bin = Path(sys.executable).parent

    def _command(self, argv: list[str]) -> list[str]:
        """``argv`` with its program taken from this interpreter's environment when it is installed there."""
        exe = self.bin / argv[0]
        return [str(exe) if exe.exists() else argv[0], *argv[1:]]

    def run(self, title: str, argv: list[str], *, capture: bool = False) -> str:
        cmd = self._command(argv)
        shown = shlex.join(argv)
        print(f"\n== {title}\n$ {shown}", flush=True)
        start, cpu_start = time.perf_counter(), children_cpu_seconds()
        stdout = ""
        if capture:
            proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=False)
            stdout = proc.stdout
            sys.stdout.write(stdout)
            returncode = proc.returncode
        else:
            returncode = subprocess.run(cmd, check=False).returncode
        seconds = time.perf_counter() - start
        if returncode != 0:
            raise FusionlocError(f"demo step '{title}' failed (exit {returncode}): {shown}")
        self.steps.append(StepLog(title, shown, seconds, children_cpu_seconds() - cpu_start))
        print(f"   ({seconds:.1f} s)", flush=True)
        return stdout

    def run_together(self, jobs: list[tuple[str, list[str]]]) -> list[StepLog]:
        """Runs the steps at the same time: each one's output goes to OUT/logs/<step>.log and its lines are
        echoed with the step's title as they come; each is logged with its own wall and CPU seconds, and
        the logs are returned in the order the steps finished. When one fails the others are stopped."""
        logs = self.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        running: list[tuple[str, str, subprocess.Popen[bytes], Path]] = []
        finished: list[StepLog] = []
        try:
            for title, argv in jobs:
                shown = shlex.join(argv)
                log_path = logs / (re.sub(r"[^A-Za-z0-9]+", "_", title).strip("_") + ".log")
                print(f"\n== {title} (at the same time as the other steps below; output in {log_path})\n$ {shown}",
                      flush=True)
                with open(log_path, "wb") as log_file:
                    proc = subprocess.Popen(self._command(argv), stdout=log_file, stderr=subprocess.STDOUT)
                running.append((title, shown, proc, log_path))
            offsets = dict.fromkeys((title for title, *_ in running), 0)
            while running:
                time.sleep(0.25)
                for title, shown, proc, log_path in list(running):
                    offsets[title] = _echo_new_lines(log_path, offsets[title], title)
                    pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
                    if pid == 0:
                        continue
                    proc.returncode = os.waitstatus_to_exitcode(status)  # reaped here, not by Popen
                    running.remove((title, shown, proc, log_path))
                    _echo_new_lines(log_path, offsets[title], title)
                    if proc.returncode != 0:
                        raise FusionlocError(f"demo step '{title}' failed (exit {proc.returncode}; its output is in "
                                             f"{log_path}): {shown}")
                    seconds = time.perf_counter() - start
                    finished.append(StepLog(title, shown, seconds, usage.ru_utime + usage.ru_stime, together=True))
                    self.steps.append(finished[-1])
                    print(f"   {title}: done ({seconds:.1f} s)", flush=True)
        finally:
            for *_, proc, _ in running:
                proc.terminate()
                proc.wait()
        return finished

    def path(self, *parts: str) -> str:
        return str(self.out.joinpath(*parts))


def _echo_new_lines(log_path: Path, offset: int, title: str) -> int:
    """Prints the complete lines written to ``log_path`` after byte ``offset``, each after ``[title]``;
    returns the offset after the last complete line."""
    with open(log_path, "rb") as log_file:
        log_file.seek(offset)
        data = log_file.read()
    end = data.rfind(b"\n") + 1
    for line in data[:end].decode("utf-8", "replace").splitlines():
        print(f"   [{title}] {line}", flush=True)
    return offset + end


def calibration_error_text(truth_yaml: Path, estimate_yaml: Path) -> str:
    from fusionloc.calib.formats import read_calibration
    from fusionloc.calib.transforms import transform_error

    truth = read_calibration(truth_yaml)
    est = read_calibration(estimate_yaml)
    rot_deg, trans_m = transform_error(est.T_cam_lidar, truth.T_cam_lidar)
    return f"calibration error against the simulator's truth: {rot_deg:.3f} deg, {trans_m * 100:.2f} cm"


def ordering_findings(table_dir: Path, splits: list[str], target_m: float) -> list[str]:
    """Whether the paper's Table 2 ordering holds on each split, from the evaluations behind the table."""
    from fusionloc.config import read_yaml_mapping
    from fusionloc.reloc.table2 import OPTIONAL_SYSTEMS, SYSTEMS

    lines = []
    for split in splits:
        m = {q: read_yaml_mapping(table_dir / f"{split}_{q}" / "metrics.yaml")
             for q in {row.query for row in SYSTEMS + OPTIONAL_SYSTEMS}
             if (table_dir / f"{split}_{q}" / "metrics.yaml").is_file()}
        t = {row.name: m[row.query][row.source]["translation_median_m"] for row in SYSTEMS + OPTIONAL_SYSTEMS
             if row.query in m and row.source in m[row.query]}
        variants_text = "".join(
            f"; {name} {t[name]:.2f} m (target: {'met' if t[name] <= target_m else 'not met'})"
            for name in ("Proposed, range only", "Proposed + odometry", "Proposed, range only + odometry",
                         "PoseNet+Depth + consensus", "PoseNet+Depth, range only + consensus", "Proposed, gated",
                         "Proposed, gated + odometry", "PoseNet+Depth, gated + consensus",
                         "PoseNet+Depth, gated + offline consensus") if name in t)
        r_rgb, r_rgbd = m["rgb"]["raw"]["rotation_median_deg"], m["rgbd"]["raw"]["rotation_median_deg"]
        best = min((row.name for row in SYSTEMS), key=t.__getitem__)
        lines.append(
            f"- {split}: lowest median translation error: {best} ({t[best]:.2f} m); "
            f"depth {'helps' if r_rgbd < r_rgb else 'does not help'} rotation ({r_rgb:.2f} -> {r_rgbd:.2f} deg); "
            f"the filter {'helps' if t['PoseNet+PF'] < t['PoseNet'] else 'does not help'} translation for rgb "
            f"({t['PoseNet']:.2f} -> {t['PoseNet+PF']:.2f} m) and "
            f"{'helps' if t['Proposed'] < t['PoseNet+Depth'] else 'does not help'} for rgbd "
            f"({t['PoseNet+Depth']:.2f} -> {t['Proposed']:.2f} m); Proposed {t['Proposed']:.2f} m "
            f"(target <= {target_m:g} m: {'met' if t['Proposed'] <= target_m else 'not met'}){variants_text}.")
    return lines


def train_argv(c: DemoConfig, channels: str, dataset: str, run_dir: str, *, resize: str | None = None,
               crop: int | None = None, frames: int = 0, seed: int = 0) -> list[str]:
    """The ``train-reloc`` command of the demo's recipe (``resize``/``crop`` default to the preset's;
    ``frames`` > 0 trains on that many evenly spaced frames of the train split)."""
    modality = ["--rgb-dropout", str(c.rgb_dropout), "--range-encoding", c.range_encoding] if channels == "rgbd" else []
    return ["train-reloc", dataset, "-o", run_dir, "--channels", channels, "--epochs", str(c.epochs),
            "--batch-size", str(c.batch_size), "--lr", str(c.lr), "--lr-schedule", c.lr_schedule,
            "--beta", f"{c.beta:g}",
            "--color-jitter", str(c.color_jitter), "--colour-encoding", c.colour_encoding, *modality,
            "--resize", resize or c.dataset_size,
            "--crop", str(crop or c.crop), *(["--train-frames", str(frames)] if frames else []), "--seed", str(seed),
            "--val-split", "val",
            "--workers", "0", "--threads", str(c.threads), "--no-progress", "--overwrite"]


def run_demo(out: Path, config: DemoConfig, preset: str) -> int:
    out.mkdir(parents=True, exist_ok=True)
    demo = Demo(out, config)
    total_start = time.perf_counter()
    c = config

    # 1. target sweep -> calibration
    demo.run("simulate a target sweep", [
        "sim-rig", "calib-sweep", demo.path("sweep"), "--poses", str(c.sweep_poses),
        "--resolution", c.sweep_resolution, "--camera-hz", str(c.sweep_camera_hz), "--world-seed", str(c.world_seed),
        "--extrinsic-seed", str(c.extrinsic_seed), "--overwrite"])
    demo.run("calibrate LiDAR-camera from the sweep", [
        "calib-lidar-cam", demo.path("sweep", "recording.bag"), "-o", demo.path("calib.yaml"),
        "--overlay", demo.path("calib_overlay"), "--export", "ros-tf", "--overwrite"])
    calib_line = calibration_error_text(out / "sweep" / "truth.yaml", out / "calib.yaml")
    print(calib_line, flush=True)

    # 2. drives -> dataset with the estimated calibration; a dataset of an earlier demo run was built
    # with that run's calibration, so it is replaced as a whole
    if (out / "dataset" / "dataset.yaml").is_file():
        print(f"replacing the earlier demo dataset in {out / 'dataset'}", flush=True)
        shutil.rmtree(out / "dataset")
    demo.run_together([(f"simulate the {split} drive", [
        "sim-rig", "drive", demo.path("drives", split), "--condition", DRIVE_CONDITIONS[split],
        "--loops", f"{c.drive_loops[split]:g}", "--images", str(images),
        "--seed", str(DRIVE_SEEDS[split]), "--world-seed", str(c.world_seed),
        "--extrinsic-seed", str(c.extrinsic_seed), "--resolution", c.drive_resolution, "--overwrite"])
        for split, images in c.drive_images.items()])
    for split in c.drive_images:
        demo.run(f"build the {split} split", [
            "build-dataset", demo.path("drives", split, "recording.bag"), "-o", demo.path("dataset"),
            "--split", split, "--calib", demo.path("calib.yaml"), "--pose-topic", "/odom",
            "--size", c.dataset_size, "--overwrite"])
    table1 = demo.run("Table 1", ["build-dataset", "--summary", demo.path("dataset")], capture=True)
    demo.run("LiDAR map of the train split", [
        "build-map", demo.path("dataset"), "--split", "train", "-o", demo.path("map"), "--no-progress",
        "--overwrite"])

    # 3. train rgb and rgbd, Table 2
    demo.run_together([(f"train PoseNet ({channels})",
                        train_argv(c, channels, demo.path("dataset"), demo.path(f"run_{channels}")))
                       for channels in ("rgb", "rgbd")])
    # val (a second drive in the training season) shows the networks within the season they saw
    splits = ["val", *(s for s in c.drive_images if s.startswith("test"))]
    table2 = demo.run("Table 2", [
        "eval-reloc", "--table", demo.path("run_rgb"), demo.path("run_rgbd"), "--splits", *splits,
        "--sigma-from", "val", "--particles", str(c.particles), "--range-only", "--gated",
        "--odometry", "--retrieval", "--map", demo.path("map"), "-o", demo.path("table2"), "--overwrite"],
        capture=True)

    findings = ordering_findings(out / "table2", splits, c.proposed_target_m)
    print("\n".join(findings), flush=True)

    # 4. relocalize the raw test1 recording, with the filter settings Table 2 matched on val
    demo.run_together([
        ("relocalize the test1 recording", [
            "relocalize", demo.path("drives", "test1", "recording.bag"), "--run", demo.path("run_rgbd"),
            "--calib", demo.path("calib.yaml"), "-o", demo.path("relocalize", "test1_pf.tum"), "--gt", "/odom",
            "--filter-from", demo.path("table2", "test1_rgbd", "metrics.yaml"), "--no-progress", "--overwrite"]),
        ("relocalize the test1 recording with the map", [
            "relocalize", demo.path("drives", "test1", "recording.bag"), "--run", demo.path("run_rgbd"),
            "--calib", demo.path("calib.yaml"), "--map", demo.path("map"), "--odometry",
            "-o", demo.path("relocalize_map", "test1.tum"),
            "--gt", "/odom", "--filter-from", demo.path("table2", "test1_rgbd", "metrics.yaml"), "--no-progress",
            "--overwrite"])])

    curve = ""
    if c.curve_frames:
        curve = demo.run("a learning-curve point", [
            "learning-curve", demo.path("dataset"), "-o", demo.path("curve"), "--frames", str(c.curve_frames),
            "--preset", preset], capture=True)

    total = time.perf_counter() - total_start
    write_report(demo, preset, calib_line, table1, table2, findings, total, curve)
    print(f"\ndemo finished in {total / 60:.1f} min; report: {out / 'report.md'}", flush=True)
    return 0


def _images(folder: Path, root: Path) -> list[str]:
    return [f"![{p.stem}]({p.relative_to(root).as_posix()})" for p in sorted(folder.rglob("*.png"))] \
        if folder.is_dir() else []


def write_report(demo: Demo, preset: str, calib_line: str, table1: str, table2: str, findings: list[str],
                 total_s: float, curve: str = "") -> None:
    from fusionloc.atomic import write_text_atomic

    out, c = demo.out, demo.config
    lines = [
        "# fusionloc demo report",
        "",
        f"Preset `{preset}` on {platform.machine()} with {os.cpu_count()} CPU cores, "
        f"{total_s / 60:.1f} minutes after set-up.",
        "",
        f"This is a demo scale, not the paper's setting (world seed {c.world_seed}): the splits drive loops "
        "of the avenue (both lanes and the U-turns): "
        + ", ".join(f"{k} {c.drive_loops[k]:g} loop(s) in {v} images" for k, v in c.drive_images.items())
        + f" at {c.drive_resolution}, datasets stored at {c.dataset_size}, networks trained from scratch for "
        f"{c.epochs} epochs on {c.crop}-px crops ({c.lr_schedule} learning rate from {c.lr:g}; quaternion weight "
        f"beta {c.beta:g} against the paper's 500; "
        + (f"colour jitter {c.color_jitter:g} for both networks and " if c.color_jitter else "")
        + (f"the colour channels as the {c.colour_encoding} encoding for both networks and "
           if c.colour_encoding != "rgb" else "")
        + f"RGB dropout {c.rgb_dropout:g} and the range channel {c.range_encoding} for rgbd, which the paper "
        "does not use: see docs/method.md). "
        "The paper's scale (5 000-frame splits, 455x256 → 224 crops, "
        "ImageNet-initialised GoogLeNet, GPU) is in docs/paper-scale.md.",
        "",
        "## 1. Calibration",
        "",
        f"{calib_line} ({c.sweep_poses} board poses, extrinsic seed {c.extrinsic_seed}).",
        "",
        *_images(out / "calib_overlay", out),
        "",
        "## 2. Dataset (Table 1)",
        "",
        "```",
        table1.rstrip(),
        "```",
        "",
        "## 3. Relocalization (Table 2)",
        "",
        "Median errors. test1 (autumn) and test2 (winter) are the paper's test conditions; val is a second drive "
        "in the training season, which also chose the checkpoints (median translation error) and set the "
        "filter's sigmas (`--sigma-from val`), so its column is not an independent test. The rows "
        "\"... + odometry\" predict the filter with the camera's motion from LiDAR odometry (scan-to-scan ICP, "
        "`--odometry`) instead of constant velocity. The rows \"... + consensus\" replace the filter by the "
        "odometry consensus: the CNN poses of the last 12 s carried to each frame by the odometry, and the largest "
        "set of them that agree, averaged (docs/method.md); \"... + offline consensus\" takes those of 24 s before "
        "and 24 s after each frame, for a recording evaluated as a whole rather than a live run. The rows "
        "\"Proposed + map\" and \"+ ICP\" add the LiDAR map of the train split (`build-map`): the filter "
        "weighs each scan against it, predicts with the odometry, and the rgbd network only seeds the particles "
        "(docs/method.md). The rows "
        "\"..., range only\" query the same rgbd network with its colour replaced by the training mean colour "
        "(`--range-only`), as RGB dropout showed it samples in training: another season changes the colours more "
        "than the range. The rows \"..., gated\" query it with its colour where the image's colour statistics are "
        "within those of the training frames and on range alone elsewhere (`--gated`), so one command serves every "
        "season.",
        "",
        "```",
        table2.rstrip(),
        "```",
        "",
        "Does the paper's ordering hold here?",
        "",
        *findings,
        "",
        *_images(out / "table2", out),
        "",
        "## 4. relocalize on the raw test1 recording",
        "",
        *_images(out / "relocalize", out),
        "",
        "With the map and LiDAR odometry (`relocalize --map --odometry`):",
        "",
        *_images(out / "relocalize_map", out),
        "",
        *([f"## 5. A learning-curve point ({c.curve_frames} training frames)", "", "```", curve.rstrip(), "```",
           "", *_images(out / "curve", out), ""] if curve else []),
        "## Commands",
        "",
        "| step | seconds | CPU seconds | command |",
        "|---|---:|---:|---|",
        *[f"| {s.title} | {s.seconds:.1f}{' (together)' if s.together else ''} | {s.cpu_seconds:.1f} | `{s.command}` |"
          for s in demo.steps],
        "",
        "Steps marked (together) ran at the same time, so their wall times overlap.",
        "",
        "Configuration: `" + repr(dataclasses.asdict(c)) + "`",
        "",
    ]
    write_text_atomic(out / "report.md", "\n".join(lines))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fusionloc-demo", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("demo-out"), help="output folder (default demo-out)")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="demo", help="sizes (default demo)")
    parser.add_argument("--world-seed", type=non_negative_int, default=None,
                        help="the simulated campus (default: the preset's, 7)")
    parser.add_argument("--images", type=split_counts, default=None, metavar="SPLIT=N,...",
                        help="camera images per split, e.g. train=800,val=150 (default: the preset's)")
    add_verbose(parser)
    return parser


def split_counts(text: str) -> dict[str, int]:
    """``train=800,val=150`` -> {"train": 800, "val": 150}; splits are those of DRIVE_SEEDS."""
    counts = {}
    for item in text.split(","):
        split, _, n = item.partition("=")
        if split not in DRIVE_SEEDS or not n.isdigit() or int(n) < 1:
            raise argparse.ArgumentTypeError(
                f"expected SPLIT=N,... with SPLIT one of {', '.join(DRIVE_SEEDS)} and N >= 1, got {item!r}")
        counts[split] = int(n)
    return counts


def run(args: argparse.Namespace) -> int:
    config = PRESETS[args.preset]
    if args.world_seed is not None:
        config = dataclasses.replace(config, world_seed=args.world_seed)
    if args.images is not None:
        config = dataclasses.replace(config, drive_images={**config.drive_images, **args.images})
    return run_demo(args.out, config, args.preset)


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
