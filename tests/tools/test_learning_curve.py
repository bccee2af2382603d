"""The learning curve's extrapolation: a power law through the largest sizes and where it reaches a target."""

import numpy as np

from fusionloc.tools.learning_curve import (
    PLOTTED,
    InputSize,
    crossing_lines,
    merged_rows,
    power_law_crossing,
    write_outputs,
)


def test_power_law_crossing_recovers_the_law():
    frames = np.array([100.0, 200.0, 400.0])
    factor, crossing = power_law_crossing(frames, 80.0 * (frames / 100.0) ** -0.5, 10.0)
    assert np.isclose(factor, 2 ** -0.5) and np.isclose(crossing, 6400.0)
    assert power_law_crossing(frames, np.array([5.0, 6.0, 7.0]), 1.0)[1] == np.inf


def test_crossing_lines_in_frames_and_cpu_hours():
    rows = []
    for frames, cpu_min in ((50, 1.0), (100, 2.0), (200, 4.0), (400, 8.0)):
        for seed, scale in ((0, 1.0), (1, 1.2), (2, 0.8)):  # the median over seeds is the law itself
            for method in PLOTTED:
                error = 40.0 * (frames / 100.0) ** -1.0 * scale
                rows.append({"frames": frames, "input": "114x64-c64", "seed": seed, "method": method,
                             "split": "test1", "translation_median_m": error if method != "PoseNet" else 30.0,
                             "rotation_median_deg": 1.0, "train_cpu_min": cpu_min, "train_wall_min": cpu_min / 2})
    lines = crossing_lines(rows, ["test1"], 5.0)
    consensus = next(line for line in lines if "| PoseNet+Depth, range only + consensus | test1 |" in line)
    cells = [c.strip() for c in consensus.split("|")[1:-1]]
    # through 100, 200, 400 frames: 40 m at 100 halves per doubling, 5 m at 800 frames, 8/400 CPU min a frame
    assert cells[3:] == ["10.00", "0.50", "800", f"{800 * 8 / 400 / 60:.1f}"]
    posenet = next(line for line in lines if "| PoseNet | test1 |" in line)
    assert "not falling" in posenet
    assert "reached (10.00 m)" in "\n".join(crossing_lines(rows, ["test1"], 12.0))
    assert "> 100× the largest size" in "\n".join(crossing_lines(rows, ["test1"], 0.01))


def _rows(size, frames_cpu, seeds=(0, 1)):
    return [{"frames": frames, "input": size, "seed": seed, "method": method, "split": split,
             "translation_median_m": 40.0 / frames ** 0.5 + seed, "rotation_median_deg": 1.0,
             "train_cpu_min": cpu_min, "train_wall_min": cpu_min / 2}
            for frames, cpu_min in frames_cpu for seed in seeds for method in PLOTTED for split in ("val", "test1")]


def test_merge_keeps_other_points_and_compares_input_sizes(tmp_path):
    small = _rows("114x64-c64", ((100, 4.0), (200, 6.0)))
    write_outputs(tmp_path, small, ["val", "test1"], 1.5)
    large = InputSize("171x96", 96)
    # a run of the larger input, and of the small input's 200-frame seed-0 point again: that one is replaced
    kept = merged_rows(tmp_path, [(100, large, 0), (200, InputSize("114x64", 64), 0)])
    assert len(kept) == len(small) * 3 // 4
    assert not [r for r in kept if (r["frames"], r["seed"]) == (200, 0)]
    assert kept == [r for r in small if (r["frames"], r["seed"]) != (200, 0)]
    rows = kept + _rows(large.name, ((100, 9.0), (200, 13.0)))
    write_outputs(tmp_path, rows, ["val", "test1"], 1.5)
    summary = (tmp_path / "curve.md").read_text()
    assert "| 171x96-c96 | 200 | Proposed |" in summary and "| 114x64-c64 | 100 | Proposed |" in summary
    assert (tmp_path / "curve_inputs.png").stat().st_size > 1000
    assert merged_rows(tmp_path / "none", []) == []
