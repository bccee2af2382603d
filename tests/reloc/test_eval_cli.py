"""`eval-reloc` end to end: TUM pose sequences, bad inputs, and Table 2 on tiny trained runs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from train_fixtures import tiny_training_args, write_tiny_dataset

from fusionloc.dataset.tum import read_tum, write_tum
from fusionloc.reloc.metrics import METRIC_KEYS
from fusionloc.reloc.synthetic import noisy_measurements, vehicle_trajectory
from fusionloc.tools.eval_reloc import main as eval_main
from fusionloc.tools.train_reloc import main as train_main

OUTPUTS = {"pred.tum", "pf.tum", "gt.tum", "errors.csv", "metrics.yaml", "trajectory.png", "error_cdf.png"}


@pytest.fixture()
def tum_pair(tmp_path: Path) -> tuple[Path, Path, np.ndarray]:
    stamps, T_true = vehicle_trajectory(120, rng=0)
    T_meas, _ = noisy_measurements(T_true, 1.0, np.radians(3.0), 0.05, rng=1)
    write_tum(tmp_path / "gt.tum", stamps, T_true)
    write_tum(tmp_path / "pred.tum", stamps[5:] + 3_000_000, T_meas[5:])  # 3 ms late, 5 frames missing
    return tmp_path / "pred.tum", tmp_path / "gt.tum", stamps


def test_pred_gt_mode_writes_everything(tum_pair: tuple[Path, Path, np.ndarray], tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    pred, gt, stamps = tum_pair
    out = tmp_path / "out"
    rc = eval_main(["--pred", str(pred), "--gt", str(gt), "--pf", "--particles", "500", "--sigma-position", "1.0",
                    "--sigma-orientation", "0.06", "-o", str(out)])
    assert rc == 0
    assert {p.name for p in out.iterdir()} == OUTPUTS
    metrics = yaml.safe_load((out / "metrics.yaml").read_text())
    assert tuple(metrics["raw"]) == METRIC_KEYS and tuple(metrics["pf"]) == METRIC_KEYS
    assert metrics["raw"]["frames"] == 115
    assert metrics["association"]["unmatched_gt"] == 5
    assert metrics["pf"]["translation_median_m"] < metrics["raw"]["translation_median_m"]
    rows = (out / "errors.csv").read_text().splitlines()
    assert rows[0].startswith("frame,stamp_s,raw_translation_m") and len(rows) == 116
    pf_stamps, _ = read_tum(out / "pf.tum")
    np.testing.assert_array_equal(pf_stamps, stamps[5:] + 3_000_000)
    assert "translation median" in capsys.readouterr().out
    # the output is refused the second time, replaced with --overwrite
    assert eval_main(["--pred", str(pred), "--gt", str(gt), "-o", str(out)]) == 1
    assert eval_main(["--pred", str(pred), "--gt", str(gt), "-o", str(out), "--overwrite"]) == 0
    assert not (out / "pf.tum").exists()


def _one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_bad_inputs_give_one_line_errors(tum_pair: tuple[Path, Path, np.ndarray], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    pred, gt, stamps = tum_pair
    out = str(tmp_path / "o")
    empty = tmp_path / "empty.tum"
    empty.write_text("# nothing\n")
    assert eval_main(["--pred", str(empty), "--gt", str(gt), "-o", out]) == 1
    assert "empty.tum" in _one_line_error(capsys)

    dup = tmp_path / "dup.tum"
    lines = gt.read_text().splitlines()
    dup.write_text("\n".join([lines[0], lines[0], *lines[1:]]) + "\n")
    assert eval_main(["--pred", str(dup), "--gt", str(gt), "-o", out]) == 1
    assert "dup.tum: duplicate stamp" in _one_line_error(capsys)

    far = tmp_path / "far.tum"
    T = read_tum(gt)[1]
    write_tum(far, stamps + 10**12, T)
    assert eval_main(["--pred", str(far), "--gt", str(gt), "-o", out]) == 1
    assert "only 0 of 120 stamps match" in _one_line_error(capsys)

    nan = tmp_path / "nan.tum"
    nan.write_text(lines[0] + "\n" + "1.0 nan 0 0 0 0 0 1\n")
    assert eval_main(["--pred", str(nan), "--gt", str(gt), "-o", out]) == 1
    assert "nan.tum" in _one_line_error(capsys)

    zero_q = tmp_path / "zeroq.tum"
    zero_q.write_text("1.0 0 0 0 0 0 0 0\n2.0 0 0 0 0 0 0 1\n")
    assert eval_main(["--pred", str(zero_q), "--gt", str(gt), "-o", out]) == 1
    assert "zeroq.tum" in _one_line_error(capsys)

    one = tmp_path / "one.tum"
    one.write_text(lines[0] + "\n")
    assert eval_main(["--pred", str(one), "--gt", str(gt), "-o", out]) == 1
    assert "need at least 2" in _one_line_error(capsys)

    assert eval_main(["--pred", str(pred), "-o", out]) == 2   # options that do not go together: usage
    assert "--pred and --gt go together" in _one_line_error(capsys)
    assert eval_main(["run_dir", "-o", out]) == 2
    assert "--split" in _one_line_error(capsys)
    assert eval_main(["-o", out]) == 2
    assert "exactly one of" in _one_line_error(capsys)
    assert eval_main(["--pred", str(pred), "--gt", str(gt), "--range-only", "-o", out]) == 2
    assert "--range-only queries a network" in _one_line_error(capsys)
    with pytest.raises(SystemExit) as usage:
        eval_main(["--pred", str(pred), "--gt", str(gt), "--particles", "0", "-o", out])
    assert usage.value.code == 2


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """A tiny dataset and an rgb and an rgbd run trained for one step each."""
    root = tmp_path_factory.mktemp("table2")
    dataset = write_tiny_dataset(root / "data", {"train": 4, "test1": 6, "test2": 5}, size_wh=(80, 64))
    runs = []
    for channels in ("rgb", "rgbd"):
        run = root / f"run_{channels}"
        rc = train_main(tiny_training_args(dataset, run, channels, 4))
        assert rc == 0
        runs.append(run)
    return dataset, runs[0], runs[1]


def test_run_mode_on_a_tiny_run(tiny_runs: tuple[Path, Path, Path], tmp_path: Path) -> None:
    dataset, _, run_rgbd = tiny_runs
    out = tmp_path / "eval"
    assert eval_main([str(run_rgbd), "--split", "test1", "--pf", "--particles", "100", "-o", str(out)]) == 0
    assert {p.name for p in out.iterdir()} == OUTPUTS
    metrics = yaml.safe_load((out / "metrics.yaml").read_text())
    assert metrics["raw"]["frames"] == 6 and metrics["pf"]["frames"] == 6
    assert metrics["source"]["channels"] == "rgbd"
    gt_stamps, _ = read_tum(out / "gt.tum")
    np.testing.assert_array_equal(gt_stamps, read_tum(dataset / "test1" / "poses.tum")[0])


def test_table2_on_tiny_runs(tiny_runs: tuple[Path, Path, Path], tmp_path: Path,
                             capsys: pytest.CaptureFixture[str]) -> None:
    dataset, run_rgb, run_rgbd = tiny_runs
    out = tmp_path / "table"
    rc = eval_main(["--table", str(run_rgb), str(run_rgbd), "--splits", "test1", "test2", "--dataset", str(dataset),
                    "--particles", "100", "--sigma-from", "train", "-o", str(out)])
    assert rc == 0
    table = (out / "table2.md").read_text()
    assert table in capsys.readouterr().out
    rows = table.splitlines()
    assert [r.split(" | ")[0] for r in rows[2:]] == ["| PoseNet", "| PoseNet+Depth", "| PoseNet+PF", "| Proposed"]
    rgbd = yaml.safe_load((out / "test2_rgbd" / "metrics.yaml").read_text())
    assert rgbd["source"]["sigma_from"] == "train"
    used = rgbd["filter"]["config"]
    assert used["sigma_position_m"] > 0
    assert used["gate_position_m"] == pytest.approx(4 * np.sqrt(2) * used["sigma_position_m"])
    proposed = rows[5].strip("| ").split(" | ")
    assert float(proposed[2]) == pytest.approx(rgbd["pf"]["translation_median_m"], abs=5e-4)
    assert float(proposed[4]) == pytest.approx(rgbd["pf"]["rotation_median_deg"], abs=5e-3)
    # the runs are checked against their columns
    assert eval_main(["--table", str(run_rgbd), str(run_rgb), "--splits", "test1", "-o", str(tmp_path / "x")]) == 1
    assert "needs a rgb run" in capsys.readouterr().err


def test_range_only_queries_ignore_the_colour(tiny_runs: tuple[Path, Path, Path]) -> None:
    from train_fixtures import scene_frame

    from fusionloc.errors import TrainingError
    from fusionloc.reloc.inference import load_run

    dataset, run_rgb, run_rgbd = tiny_runs
    rgb, range_mm = scene_frame(1.0, (80, 64), np.random.default_rng(0))
    recoloured = (255 - rgb).astype(np.uint8)
    full, ranged = load_run(run_rgbd), load_run(run_rgbd, range_only=True)
    assert not np.allclose(full.predict(rgb, range_mm), full.predict(recoloured, range_mm))
    np.testing.assert_array_equal(ranged.predict(rgb, range_mm), ranged.predict(recoloured, range_mm))
    # a split predicts as its frames one by one do
    frame = ranged.predict_split(dataset, "test1")[0]
    assert not np.allclose(frame, full.predict_split(dataset, "test1")[0])
    with pytest.raises(TrainingError, match="need an rgbd model"):
        load_run(run_rgb, range_only=True)


def test_test_crops_query_the_width_of_each_image(tiny_runs: tuple[Path, Path, Path], tmp_path: Path) -> None:
    from fusionloc.dataset.layout import read_manifest
    from fusionloc.errors import TrainingError
    from fusionloc.reloc.data import read_range_mm, read_rgb
    from fusionloc.reloc.inference import load_run

    dataset, _, run_rgbd = tiny_runs
    centre, spread = load_run(run_rgbd), load_run(run_rgbd, crops=5)
    T_spread = spread.predict_split(dataset, "test1", batch_size=4)
    assert T_spread.shape == (6, 4, 4) and not np.allclose(T_spread, centre.predict_split(dataset, "test1"))
    # one frame queried alone gives what the split gave it
    rgb_path = dataset / read_manifest(dataset, "test1").rgb_paths[2]
    rgb, range_mm = read_rgb(rgb_path), read_range_mm(dataset / "test1" / "range" / rgb_path.name)
    np.testing.assert_allclose(spread.predict(rgb, range_mm), T_spread[2], atol=1e-5)
    out = tmp_path / "eval"
    assert eval_main([str(run_rgbd), "--split", "test1", "--test-crops", "5", "-o", str(out)]) == 0
    metrics = yaml.safe_load((out / "metrics.yaml").read_text())
    assert metrics["source"]["test_crops"] == 5
    np.testing.assert_allclose(read_tum(out / "pred.tum")[1], T_spread, atol=1e-5)
    with pytest.raises(TrainingError, match="crops: expected at least 1"):
        load_run(run_rgbd, crops=0)
    assert eval_main(["--pred", str(out / "pred.tum"), "--gt", str(out / "gt.tum"), "--test-crops", "3",
                      "-o", str(tmp_path / "p")]) == 2


def test_table2_range_only_rows(tiny_runs: tuple[Path, Path, Path], tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    dataset, run_rgb, run_rgbd = tiny_runs
    out = tmp_path / "table"
    assert eval_main(["--table", str(run_rgb), str(run_rgbd), "--splits", "test1", "--dataset", str(dataset),
                      "--particles", "100", "--sigma-from", "train", "--range-only", "-o", str(out)]) == 0
    rows = (out / "table2.md").read_text().splitlines()
    assert [r.split(" | ")[0] for r in rows[2:]] == ["| PoseNet", "| PoseNet+Depth", "| PoseNet+PF", "| Proposed",
                                                     "| PoseNet+Depth, range only", "| Proposed, range only"]
    ranged = yaml.safe_load((out / "test1_rgbd-range" / "metrics.yaml").read_text())
    assert ranged["source"]["range_only"] is True
    assert yaml.safe_load((out / "test1_rgbd" / "metrics.yaml").read_text())["source"]["range_only"] is False
    assert float(rows[6].strip("| ").split(" | ")[1]) == pytest.approx(ranged["raw"]["translation_median_m"], abs=5e-4)
    # the run mode gives the same range-only errors
    single = tmp_path / "single"
    assert eval_main([str(run_rgbd), "--split", "test1", "--range-only", "-o", str(single)]) == 0
    assert yaml.safe_load((single / "metrics.yaml").read_text())["raw"] == ranged["raw"]
    # an rgb run in the rgbd column cannot be queried on range
    capsys.readouterr()
    assert eval_main(["--table", str(run_rgb), str(run_rgb), "--splits", "test1", "--range-only",
                      "-o", str(tmp_path / "x")]) == 1
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_range_only_and_gated_queries_refuse_a_network_trained_without_rgb_dropout(
        tiny_runs: tuple[Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from fusionloc.errors import TrainingError
    from fusionloc.reloc.inference import load_run

    dataset, run_rgb, _ = tiny_runs
    run = tmp_path / "run_no_dropout"
    assert train_main(tiny_training_args(dataset, run, "rgbd", 4, rgb_dropout=False)) == 0
    load_run(run)  # queried with its colour it is fine
    with pytest.raises(TrainingError, match="gated queries need a network trained with --rgb-dropout > 0"):
        load_run(run, gated=True)
    capsys.readouterr()
    out = tmp_path / "table"
    assert eval_main(["--table", str(run_rgb), str(run), "--splits", "test1", "--range-only", "-o", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "range-only queries need a network trained with --rgb-dropout" in err[0]
    assert str(run) in err[0] and not out.exists()


@pytest.fixture(scope="module")
def seasons_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """A dataset whose test2 is test1 under snow (every colour lifted towards white), and an rgb and
    an rgbd run trained for one epoch on its 20 training frames."""
    root = tmp_path_factory.mktemp("seasons")
    dataset = write_tiny_dataset(root / "data", {"train": 20, "test1": 6, "test2": 6}, size_wh=(80, 64))
    for path in sorted((dataset / "test2" / "rgb").glob("*.png")):
        bgr = cv2.imread(str(path))
        cv2.imwrite(str(path), (0.3 * bgr + 170.0).astype(np.uint8))
    runs = []
    for channels in ("rgb", "rgbd"):
        run = root / f"run_{channels}"
        assert train_main(tiny_training_args(dataset, run, channels, 4)) == 0
        runs.append(run)
    return dataset, runs[0], runs[1]


def test_gated_queries_use_the_colour_of_the_training_season_only(seasons_run: tuple[Path, Path, Path]) -> None:
    from fusionloc.errors import TrainingError
    from fusionloc.reloc.inference import load_run

    dataset, run_rgb, run_rgbd = seasons_run
    full, ranged, gated = load_run(run_rgbd), load_run(run_rgbd, range_only=True), load_run(run_rgbd, gated=True)
    # the training season keeps its colour, the snow gets range alone
    np.testing.assert_array_equal(gated.predict_split(dataset, "test1"), full.predict_split(dataset, "test1"))
    assert gated.split_familiar(dataset, "test1").all()
    np.testing.assert_array_equal(gated.predict_split(dataset, "test2"), ranged.predict_split(dataset, "test2"))
    assert not gated.split_familiar(dataset, "test2").any()
    assert not np.allclose(ranged.predict_split(dataset, "test1"), full.predict_split(dataset, "test1"))
    # one frame at a time as in a split
    bgr = cv2.imread(str(sorted((dataset / "test2" / "rgb").glob("*.png"))[0]))
    range_mm = cv2.imread(str(sorted((dataset / "test2" / "range").glob("*.png"))[0]), cv2.IMREAD_UNCHANGED)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(gated.predict(rgb, range_mm), ranged.predict(rgb, range_mm))
    with pytest.raises(TrainingError, match="gated queries need an rgbd model"):
        load_run(run_rgb, gated=True)
    with pytest.raises(TrainingError, match="either range-only or gated"):
        load_run(run_rgbd, range_only=True, gated=True)
    with pytest.raises(TrainingError, match="gated queries need the training split 'train'"):
        load_run(run_rgbd, gated=True).appearance(dataset / "test1")


def test_table2_gated_rows(seasons_run: tuple[Path, Path, Path], tmp_path: Path,
                           capsys: pytest.CaptureFixture[str]) -> None:
    dataset, run_rgb, run_rgbd = seasons_run
    out = tmp_path / "table"
    assert eval_main(["--table", str(run_rgb), str(run_rgbd), "--splits", "test1", "test2", "--particles", "100",
                      "--sigma-from", "test1", "--range-only", "--gated", "-o", str(out)]) == 0
    rows = [r.split(" | ")[0] for r in (out / "table2.md").read_text().splitlines()[2:]]
    assert rows[-2:] == ["| PoseNet+Depth, gated", "| Proposed, gated"]
    metrics = {name: yaml.safe_load((out / name / "metrics.yaml").read_text())
               for name in ("test1_rgbd", "test1_rgbd-gated", "test2_rgbd-range", "test2_rgbd-gated")}
    assert metrics["test1_rgbd-gated"]["source"]["gated"] == {"familiar_frames": 6, "frames": 6}
    assert metrics["test2_rgbd-gated"]["source"]["gated"] == {"familiar_frames": 0, "frames": 6}
    # each split is filtered with the sigmas of the query its frames got
    for colour, gated in (("test1_rgbd", "test1_rgbd-gated"), ("test2_rgbd-range", "test2_rgbd-gated")):
        assert metrics[gated]["raw"] == metrics[colour]["raw"]
        assert metrics[gated]["filter"]["config"] == metrics[colour]["filter"]["config"]
    # the run mode: one kind of query at a time
    assert eval_main([str(run_rgbd), "--split", "test2", "--range-only", "--gated", "-o", str(tmp_path / "x")]) == 2
    assert "one of --range-only and --gated" in _one_line_error(capsys)
    single = tmp_path / "single"
    assert eval_main([str(run_rgbd), "--split", "test2", "--gated", "--pf", "--particles", "100",
                      "--sigma-from", "test1", "-o", str(single)]) == 0
    assert yaml.safe_load((single / "metrics.yaml").read_text())["raw"] == metrics["test2_rgbd-gated"]["raw"]


def test_table2_retrieval_row_is_the_nearest_training_image(tiny_runs: tuple[Path, Path, Path], tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    from fusionloc.reloc.metrics import pose_errors
    from fusionloc.reloc.retrieval import RetrievalIndex
    from fusionloc.reloc.split_eval import split_truth

    dataset, run_rgb, run_rgbd = tiny_runs
    out = tmp_path / "table"
    assert eval_main(["--table", str(run_rgb), str(run_rgbd), "--splits", "test1", "--dataset", str(dataset),
                      "--particles", "100", "--sigma-from", "train", "--retrieval", "-o", str(out)]) == 0
    rows = {r.split(" | ")[0].strip("| "): r.strip("| ").split(" | ") for r in
            (out / "table2.md").read_text().splitlines()[2:]}
    retrieved, _ = RetrievalIndex.from_split(dataset, "train").query_split(dataset, "test1")
    t_err, r_err = pose_errors(retrieved, split_truth(dataset, "test1")[1], "retrieved", "truth")
    assert float(rows["Retrieval (nearest training image)"][1]) == pytest.approx(np.median(t_err), abs=5e-4)
    assert float(rows["Retrieval (nearest training image)"][2]) == pytest.approx(np.median(r_err), abs=5e-3)
    assert yaml.safe_load((out / "test1_retrieval" / "metrics.yaml").read_text())["source"]["database"] == "train"
    capsys.readouterr()
    assert eval_main([str(run_rgbd), "--split", "test1", "--retrieval", "-o", str(tmp_path / "x")]) == 2
    assert "--retrieval is a row of --table" in capsys.readouterr().err and not (tmp_path / "x").exists()
