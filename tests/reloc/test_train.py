"""train-reloc end to end on tiny datasets: CLI, overfitting, resume, inference, bad input."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from train_fixtures import write_tiny_dataset

from fusionloc.calib.transforms import transform_error
from fusionloc.dataset.layout import read_manifest
from fusionloc.errors import DatasetError, TrainingError
from fusionloc.reloc import loss as loss_module
from fusionloc.reloc.checkpoint import load_checkpoint
from fusionloc.reloc.data import labels_from_poses, poses_from_labels
from fusionloc.reloc.inference import load_run
from fusionloc.reloc.run_config import TrainConfig, read_config
from fusionloc.reloc.split_eval import run_dataset
from fusionloc.reloc.train import to_channels_last, train
from fusionloc.tools.train_reloc import build_parser, main, resolve_config

TINY = ["--resize", "80x64", "--crop", "64", "--batch-size", "4", "--workers", "0", "--threads", "1",
        "--no-progress"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("tiny"), {"train": 8, "val": 4}, size_wh=(96, 72))


def tiny_config(dataset: Path, run_dir: Path, **changes: object) -> TrainConfig:
    cfg = TrainConfig(dataset=str(dataset), run_dir=str(run_dir), resize=[80, 64], crop=64, batch_size=4,
                      workers=0, threads=1, progress=False, epochs=1)
    return replace(cfg, **changes)


def test_cli_tiny_run_end_to_end(dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run = tmp_path / "run"
    assert main([str(dataset), "-o", str(run), "--epochs", "1", "--val-split", "val", *TINY, "--workers", "1"]) == 0
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint_best.pt", "checkpoint_last.pt", "config.yaml",
                                                     "metrics.csv"]
    lines = (run / "metrics.csv").read_text().splitlines()
    assert lines[0].startswith("epoch,loss,loss_aux1,loss_aux2,loss_final,") and len(lines) == 2
    assert float(lines[1].split(",")[7]) > 0  # val_median_m
    cfg = TrainConfig.from_dict(read_config(run / "config.yaml"))
    assert cfg == tiny_config(dataset, run, val_split="val", workers=1)

    predictor = load_run(run)
    assert predictor.channels == "rgbd"
    T = predictor.predict_split(dataset, "val", batch_size=3)
    assert T.shape == (4, 4, 4) and T.dtype == np.float64
    # predictions live in map coordinates (training mean added back in float64)
    assert np.abs(T[:, :3, 3] - predictor.train_positions_m.mean(axis=0)).max() < 50
    assert predictor.train_positions_m.shape == (8, 3)
    # the position output scale is the spread of the training positions (at least 1 m per axis)
    spread_m = np.maximum(predictor.train_positions_m.std(axis=0), 1.0)
    np.testing.assert_allclose(predictor.net.position_scale_m.numpy(), spread_m, rtol=1e-5)
    from train_fixtures import scene_frame  # a frame at the stored size
    rgb, range_mm = scene_frame(1.0, (96, 72), np.random.default_rng(0))
    single = predictor.predict(rgb, range_mm)
    assert single.shape == (4, 4) and np.allclose(single[:3, :3] @ single[:3, :3].T, np.eye(3), atol=1e-9)
    with pytest.raises(TrainingError, match="range_mm_uint16 is missing"):
        predictor.predict(rgb, None)

    # a relative dataset path is stored absolute: eval-reloc finds it from another working folder
    monkeypatch.chdir(dataset.parent)
    relative_run = tmp_path / "relative"
    assert main([dataset.name, "-o", str(relative_run), "--epochs", "1", "--range-encoding", "metres-filled",
                 "--colour-encoding", "gradient", *TINY]) == 0
    encoded = load_run(relative_run)
    assert (encoded.range_encoding, encoded.colour_encoding) == ("metres-filled", "gradient")  # queried as trained
    assert (predictor.range_encoding, predictor.colour_encoding) == ("metres", "rgb")
    # one raw frame is encoded as the dataset's frames are
    from fusionloc.dataset.layout import range_relpath_for, read_manifest
    from fusionloc.reloc.data import read_range_mm, read_rgb
    first = read_manifest(dataset, "val").rgb_paths[0]
    single = encoded.predict(read_rgb(dataset / first), read_range_mm(dataset / range_relpath_for(first)))
    np.testing.assert_allclose(single, encoded.predict_split(dataset, "val")[0], atol=1e-4)
    stored = Path(read_config(relative_run / "config.yaml")["dataset"])
    assert stored.is_absolute() and stored.resolve() == dataset.resolve()
    monkeypatch.chdir(tmp_path)
    assert run_dataset(relative_run, None).resolve() == dataset.resolve()

    # the saved config reloads: --config gives the same setup; the output exists without --overwrite
    reloaded = resolve_config(build_parser().parse_args(["--config", str(run / "config.yaml"), "-o", "other"]))
    assert reloaded == replace(cfg, run_dir="other")
    assert main(["--config", str(run / "config.yaml")]) == 1
    # --resume continues from RUN/config.yaml and checkpoint_last.pt
    assert main(["-o", str(run), "--resume", "--epochs", "2"]) == 0
    assert [line.split(",")[0] for line in (run / "metrics.csv").read_text().splitlines()] == ["epoch", "1", "2"]


def test_config_file_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "cfg.yaml"
    path.write_text("epochs: ten\n")
    assert main(["data", "-o", str(tmp_path / "run"), "--config", str(path)]) == 1
    assert "cfg.yaml: epochs: expected" in capsys.readouterr().err
    path.write_text("epoch: 3\n")
    assert main(["data", "-o", str(tmp_path / "run"), "--config", str(path)]) == 1
    assert "unknown config keys ['epoch']" in capsys.readouterr().err


def test_labels_round_trip_in_float64(dataset: Path) -> None:
    manifest = read_manifest(dataset, "train")
    mean = manifest.T_world_cam[:, :3, 3].mean(axis=0)
    xyz, q = labels_from_poses(manifest.T_world_cam, mean)
    assert np.all(q[:, 0] >= 0) and np.abs(xyz).max() < 10
    back = poses_from_labels(xyz, q, mean)
    for T_est, T_true in zip(back, manifest.T_world_cam, strict=True):
        deg, m = transform_error(T_est, T_true)
        assert deg < 1e-3 and m < 1e-5


def test_overfit_drives_loss_down(dataset: Path, tmp_path: Path) -> None:
    cfg = tiny_config(dataset, tmp_path / "run", channels="rgb", train_split="val", epochs=8, lr=1e-3,
                      dropout=0.0, dropout_aux=0.0)
    result = train(cfg)
    losses = [row["loss"] for row in result.metrics]
    assert losses[-1] < 0.5 * losses[0], losses


def test_resume_is_bit_identical(dataset: Path, tmp_path: Path) -> None:
    cfg = tiny_config(dataset, tmp_path / "a", epochs=2, learn_weights=True, train_split="val", batch_size=2)
    straight = train(cfg)
    train(replace(cfg, run_dir=str(tmp_path / "b"), epochs=1))
    resumed = train(replace(cfg, run_dir=str(tmp_path / "b")), resume=True)
    a = load_checkpoint(tmp_path / "a" / "checkpoint_last.pt")
    b = load_checkpoint(tmp_path / "b" / "checkpoint_last.pt")
    assert a["epoch"] == b["epoch"] == 2
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    assert torch.equal(a["criterion"]["s_q"], b["criterion"]["s_q"])
    assert [r["loss"] for r in straight.metrics] == [r["loss"] for r in resumed.metrics]


def test_channels_last_trains_the_same_network(dataset: Path, tmp_path: Path) -> None:
    """Channels-last is a memory layout: the same network computes the same poses in it, and training
    in it follows the same loss curve to 0.3 % (Adam's steps on near-zero gradients make single weights
    differ, and the quaternion loss may take the other sign for a prediction nearly orthogonal to its label)."""
    from fusionloc.reloc.posenet import PoseNet

    torch.manual_seed(0)
    net = PoseNet(4).eval()
    x = torch.randn(2, 4, 64, 64)
    with torch.no_grad():
        nchw = net(x)  # eval: the final head's (xyz, q)
        nhwc = to_channels_last(net)(x.contiguous(memory_format=torch.channels_last))
    for a, b in zip(nchw, nhwc, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    cfg = tiny_config(dataset, tmp_path / "nhwc", train_split="val", epochs=2, lr=1e-3, dropout=0.0,
                      dropout_aux=0.0)
    assert cfg.channels_last
    last = train(cfg)
    default = train(replace(cfg, run_dir=str(tmp_path / "nchw"), channels_last=False))
    assert read_config(tmp_path / "nhwc" / "config.yaml")["channels_last"] is True
    np.testing.assert_allclose([r["loss"] for r in last.metrics], [r["loss"] for r in default.metrics], rtol=3e-3)


def test_nan_loss_stops_and_keeps_last_good_checkpoint(dataset: Path, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = tiny_config(dataset, tmp_path / "run", channels="rgb")
    train(cfg)
    before = (tmp_path / "run" / "checkpoint_last.pt").read_bytes()
    monkeypatch.setattr(loss_module, "position_error", lambda a, b: torch.full((), float("nan")))
    with pytest.raises(TrainingError, match=r"not finite.*epoch 2 step 1.*checkpoint_last\.pt"):
        train(replace(cfg, epochs=2), resume=True)
    assert (tmp_path / "run" / "checkpoint_last.pt").read_bytes() == before


def _write_bad_manifest(root: Path, body: str) -> None:
    (root / "dataset_bad.txt").write_text("h1\nh2\n\n" + body)


def test_bad_input_is_one_line_exit_1(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert main([str(dataset), "-o", str(out), "--train-split", "nosuch", *TINY]) == 1
    assert "dataset_nosuch.txt" in capsys.readouterr().err

    bad = write_tiny_dataset(tmp_path / "bad", {"train": 4}, size_wh=(80, 64))
    _write_bad_manifest(bad, "")
    assert main([str(bad), "-o", str(out), "--train-split", "bad", *TINY]) == 1
    assert "is empty" in capsys.readouterr().err
    _write_bad_manifest(bad, "train/rgb/000000.png 1 2 three 1 0 0 0\n")
    assert main([str(bad), "-o", str(out), "--train-split", "bad", *TINY]) == 1
    assert "dataset_bad.txt:4" in capsys.readouterr().err

    (bad / "train" / "range" / "000002.png").unlink()
    assert main([str(bad), "-o", str(out), *TINY]) == 1
    err = capsys.readouterr().err
    assert "range/000002.png" in err and len(err.strip().splitlines()) == 1

    rgb_only = write_tiny_dataset(tmp_path / "rgbonly", {"train": 4}, size_wh=(80, 64), with_range=False)
    assert main([str(rgb_only), "-o", str(out), "--channels", "rgbd", *TINY]) == 1
    assert "no range/ folder" in capsys.readouterr().err

    nan_pose = tmp_path / "huge"
    write_tiny_dataset(nan_pose, {"train": 4}, size_wh=(80, 64))
    lines = (nan_pose / "dataset_train.txt").read_text().splitlines()
    lines[3] = lines[3].split()[0] + " 3e38 0 0 1 0 0 0"
    lines[4] = lines[4].split()[0] + " -3e38 0 0 1 0 0 0"
    (nan_pose / "dataset_train.txt").write_text("\n".join(lines) + "\n")
    assert main([str(nan_pose), "-o", str(tmp_path / "nan_run"), "--channels", "rgb", *TINY]) == 1
    assert "not finite" in capsys.readouterr().err
    assert not (tmp_path / "nan_run" / "checkpoint_last.pt").exists()

    assert main([str(dataset), "-o", str(out), "--pretrained", str(tmp_path / "absent.pth"), *TINY]) == 1
    assert "absent.pth" in capsys.readouterr().err
    other = tmp_path / "other.pth"
    torch.save({"conv1.conv.weight": torch.zeros(32, 3, 7, 7)}, other)
    assert main([str(dataset), "-o", str(out), "--pretrained", str(other), *TINY]) == 1
    assert "conv1.conv.weight (32, 3, 7, 7) vs model (64, 4, 7, 7)" in capsys.readouterr().err
    assert not out.exists()


def test_checkpoint_channels_mismatch_and_resume_checks(dataset: Path, tmp_path: Path) -> None:
    cfg = tiny_config(dataset, tmp_path / "run", channels="rgbd")
    train(cfg)
    with pytest.raises(TrainingError, match=r"channels: 'rgbd' -> 'rgb'"):
        train(replace(cfg, channels="rgb", epochs=2), resume=True)
    rgb_only = write_tiny_dataset(tmp_path / "rgbonly", {"test": 2}, size_wh=(80, 64), with_range=False)
    with pytest.raises(TrainingError, match="expects rgbd input"):
        load_run(tmp_path / "run", which="last").predict_split(rgb_only, "test")
    with pytest.raises(DatasetError, match="dataset_absent.txt"):
        load_run(tmp_path / "run").predict_split(dataset, "absent")
    with pytest.raises(TrainingError, match="nothing to resume"):
        train(replace(cfg, run_dir=str(tmp_path / "empty")), resume=True)


def test_weight_average_of_the_last_epochs(dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = tiny_config(dataset, tmp_path / "swa", epochs=3, swa_epochs=2, train_split="val", batch_size=2,
                      val_split="val")
    result = train(cfg)
    assert result.swa_value is not None and result.swa_value > 0
    two = train(replace(cfg, run_dir=str(tmp_path / "two"), epochs=2, swa_epochs=0))
    assert two.swa_value is None and not (tmp_path / "two" / "checkpoint_swa.pt").exists()
    w2 = load_checkpoint(tmp_path / "two" / "checkpoint_last.pt")["model"]
    w3 = load_checkpoint(tmp_path / "swa" / "checkpoint_last.pt")["model"]
    swa = load_checkpoint(tmp_path / "swa" / "checkpoint_swa.pt")
    assert swa["swa_val_median_m"] == result.swa_value and "optimizer" not in swa
    for key, value in swa["model"].items():
        if "running_" in key or "num_batches" in key:
            continue   # batch-norm statistics are re-estimated, not averaged
        torch.testing.assert_close(value, (w2[key] + w3[key]) / 2, rtol=1e-5, atol=1e-6, msg=key)
    bn = next(k for k in swa["model"] if k.endswith("running_mean"))
    assert not torch.equal(swa["model"][bn], w3[bn])
    # the running average travels in checkpoint_last.pt: a run stopped after epoch 2 and resumed
    # averages the same weights
    from fusionloc.reloc import train as train_module

    def stop_at_third(cfg: TrainConfig, epoch: int) -> float:
        if epoch == 2:
            raise KeyboardInterrupt
        return cfg.lr

    with monkeypatch.context() as patch:
        patch.setattr(train_module, "epoch_lr", stop_at_third)
        with pytest.raises(KeyboardInterrupt):
            train(replace(cfg, run_dir=str(tmp_path / "resumed")))
    train(replace(cfg, run_dir=str(tmp_path / "resumed")), resume=True)
    again = load_checkpoint(tmp_path / "resumed" / "checkpoint_swa.pt")["model"]
    for key, value in swa["model"].items():
        assert torch.equal(value, again[key]), key
    assert load_run(tmp_path / "swa", which="swa").channels == "rgbd"
    with pytest.raises(TrainingError, match="swa_epochs: expected 0 .. epochs"):
        train(replace(cfg, swa_epochs=4))
