"""Loss, labels and the data pipeline of train-reloc, checked against hand-computed values."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from train_fixtures import write_tiny_dataset

from fusionloc.errors import DatasetError, TrainingError
from fusionloc.reloc.data import (
    PoseDataset,
    compute_normalization,
    crop_offsets,
    evaluation_crops,
    read_range_mm,
    stack_channels,
)
from fusionloc.reloc.loss import PoseLoss


def _outputs() -> tuple[list[tuple[torch.Tensor, torch.Tensor]], torch.Tensor, torch.Tensor]:
    xyz_true = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    q_true = torch.tensor([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    xyz_pred = xyz_true + torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 1.0]])  # errors 5 and 1 -> mean 3
    q_pred = torch.tensor([[2.0, 0.0, 0.0, 0.0], [0.0, 3.0, 0.0, 0.0]])  # unit errors 0 and sqrt(2)
    return [(xyz_pred, q_pred)] * 3, xyz_true, q_true


def test_fixed_beta_loss_matches_hand_computation() -> None:
    outputs, xyz, q = _outputs()
    total, heads = PoseLoss(beta=10.0)(outputs, xyz, q)
    per_head = 3.0 + 10.0 * math.sqrt(2) / 2
    assert [h.item() for h in heads] == pytest.approx([per_head] * 3)
    assert total.item() == pytest.approx(1.6 * per_head)


def test_quaternion_error_is_the_same_for_q_and_minus_q() -> None:
    from fusionloc.reloc.loss import quaternion_error

    q_true = torch.tensor([[0.6, 0.0, 0.0, 0.8], [0.0, 1.0, 0.0, 0.0]])
    q_pred = torch.tensor([[-1.2, 0.0, 0.0, -1.6], [0.0, 0.6, 0.8, 0.0]])  # -2 q, and 0.8 rad away
    expected = (0.0 + math.sqrt(0.4**2 + 0.8**2)) / 2
    assert quaternion_error(q_pred, q_true).item() == pytest.approx(expected)
    assert quaternion_error(-q_pred, q_true).item() == pytest.approx(expected)


def test_learned_weights_start_at_kendall_values_and_train() -> None:
    outputs, xyz, q = _outputs()
    criterion = PoseLoss(learn_weights=True)
    assert (criterion.s_x.item(), criterion.s_q.item()) == (0.0, -3.0)
    total, heads = criterion(outputs, xyz, q)
    # Kendall & Cipolla 2017: exp(-s_x) L_x + s_x + exp(-s_q) L_q + s_q
    assert heads[0].item() == pytest.approx(3.0 + math.exp(3.0) * math.sqrt(2) / 2 - 3.0)
    total.backward()
    assert criterion.s_x.grad is not None and criterion.s_q.grad is not None


def test_resize_keeps_range_values_and_crops_are_seeded() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (72, 96, 3), dtype=np.uint8)
    range_mm = rng.choice(np.array([0, 1500, 7000], dtype=np.uint16), (72, 96))
    image = stack_channels(rgb, range_mm, (80, 64))
    assert image.shape == (64, 80, 4) and image.dtype == np.float32
    assert set(np.unique(np.round(image[..., 3] * 1000))) <= {0.0, 1500.0, 7000.0}  # nearest: no blending
    assert 0.0 <= image[..., :3].min() and image[..., :3].max() <= 1.0
    assert crop_offsets((64, 80), 64, None) == (0, 8)
    a = crop_offsets((64, 80), 64, np.random.default_rng((0, 1, 5)))
    assert a == crop_offsets((64, 80), 64, np.random.default_rng((0, 1, 5)))
    with pytest.raises(TrainingError, match="crop: 100 px"):
        crop_offsets((64, 80), 100, None)
    with pytest.raises(DatasetError, match="differ in size"):
        stack_channels(rgb, range_mm[:10], (80, 64))


def test_test_crops_span_the_width_and_stack_per_sample(tmp_path: Path) -> None:
    image = np.arange(64 * 80 * 4, dtype=np.float32).reshape(64, 80, 4)
    assert [view[0, 0, 0] for view in evaluation_crops(image, 64, 3)] == [image[0, c, 0] for c in (0, 8, 16)]
    (centre,) = evaluation_crops(image, 64, 1)
    np.testing.assert_array_equal(centre, image[:, 8:72])
    root = write_tiny_dataset(tmp_path / "d", {"train": 3}, size_wh=(80, 64))
    norm = compute_normalization(root, "train", "rgbd", (80, 64))
    single = PoseDataset(root, "train", "rgbd", (80, 64), 64, norm, train=False)
    stacked = PoseDataset(root, "train", "rgbd", (80, 64), 64, norm, train=False, crops=5)
    images, xyz, _ = stacked[1]
    assert images.shape == (5, 4, 64, 64)
    torch.testing.assert_close(images[2], single[1][0])  # the middle of 5 crops over 17 columns is the centre
    assert not torch.equal(images[0], images[4])
    torch.testing.assert_close(xyz, single[1][1])
    ranged = PoseDataset(root, "train", "rgbd", (80, 64), 64, norm, train=False, range_only=True, crops=5)[1][0]
    torch.testing.assert_close(ranged[:, 3], images[:, 3])
    assert torch.all(ranged[:, :3] == ranged[0, :3, :1, :1])  # every crop's colour blanked to one value
    with pytest.raises(TrainingError, match="crops: expected 1 in training"):
        PoseDataset(root, "train", "rgbd", (80, 64), 64, norm, train=True, crops=3)


def test_median_of_crops_outvotes_a_stray_crop() -> None:
    from scipy.spatial.transform import Rotation

    from fusionloc.calib.transforms import quat_wxyz_from_xyzw
    from fusionloc.reloc.inference import median_of_crops
    from fusionloc.reloc.quaternion import angle_error_deg

    rng = np.random.default_rng(3)
    truth_q = quat_wxyz_from_xyzw(Rotation.from_euler("z", [[30.0], [-120.0]], degrees=True).as_quat())
    truth_xyz = np.array([[10.0, -4.0, 1.5], [-30.0, 2.0, 1.4]])
    xyz = truth_xyz[:, None] + rng.normal(0.0, 0.05, (2, 7, 3))
    xyz[:, 1] += 40.0  # one crop sees a look-alike place
    q = truth_q[:, None] * rng.uniform(0.5, 2.0, (2, 7, 1))  # unnormalised, as the head gives them
    q[:, 2] *= -1.0  # the same rotation on the other hemisphere
    q[:, 4] = quat_wxyz_from_xyzw(Rotation.from_euler("z", [[210.0], [60.0]], degrees=True).as_quat())  # flipped
    xyz_median, q_median = median_of_crops(xyz, q)
    assert np.abs(xyz_median - truth_xyz).max() < 0.15
    assert np.allclose(np.linalg.norm(q_median, axis=1), 1.0)
    assert angle_error_deg(q_median, truth_q).max() < 1e-6
    assert angle_error_deg(q[:, 0] / np.linalg.norm(q[:, 0], axis=1, keepdims=True), truth_q).max() < 1e-6


def test_normalization_from_training_split(tmp_path: Path) -> None:
    root = write_tiny_dataset(tmp_path / "d", {"train": 6}, size_wh=(80, 64))
    norm = compute_normalization(root, "train", "rgbd", (80, 64))
    data = PoseDataset(root, "train", "rgbd", (80, 64), 64, norm, train=False)
    images = torch.stack([data[i][0] for i in range(len(data))])
    assert images.shape == (6, 4, 64, 64)
    # statistics of the full frames; the centre crops are close to zero mean and unit spread
    assert images.mean(dim=(0, 2, 3)).abs().max() < 0.3
    assert torch.all((images.std(dim=(0, 2, 3)) > 0.5) & (images.std(dim=(0, 2, 3)) < 1.5))
    assert norm.std[3] > 0.1 and norm.position_mean_m[2] == pytest.approx(30.0)
    xyz = torch.stack([data[i][1] for i in range(len(data))])
    assert xyz.mean(dim=0).abs().max() < 1e-4  # centred in float64 before the float32 cast


def test_training_on_evenly_spaced_frames_of_the_split(tmp_path: Path) -> None:
    from fusionloc.dataset.layout import read_manifest
    from fusionloc.reloc.run_config import TrainConfig

    root = write_tiny_dataset(tmp_path / "d", {"train": 9}, size_wh=(80, 64))
    whole = read_manifest(root, "train")
    part = whole.evenly_spaced(3)
    assert part.rgb_paths == [whole.rgb_paths[i] for i in (0, 4, 8)]
    assert np.array_equal(part.T_world_cam, whole.T_world_cam[[0, 4, 8]])
    assert whole.evenly_spaced(0) is whole and whole.evenly_spaced(20) is whole
    norm = compute_normalization(root, "train", "rgbd", (80, 64), frames=3)
    data = PoseDataset(root, "train", "rgbd", (80, 64), 64, norm, train=True, frames=3)
    assert len(data) == 3
    assert norm.position_mean_m == pytest.approx(part.T_world_cam[:, :3, 3].mean(axis=0))
    with pytest.raises(TrainingError, match="train_frames"):
        TrainConfig(dataset="d", run_dir="r", train_frames=-1).validate()


def test_range_png_must_be_uint16(tmp_path: Path) -> None:
    import cv2

    path = tmp_path / "range.png"
    cv2.imwrite(str(path), np.zeros((4, 4), np.uint8))
    with pytest.raises(DatasetError, match="range.png: expected a single-channel uint16"):
        read_range_mm(path)


def test_position_scale_is_the_per_axis_spread_with_a_floor() -> None:
    from fusionloc.reloc.train import position_scale_m

    rng = np.random.default_rng(0)
    positions = torch.from_numpy(np.column_stack([rng.normal(5e5, 40.0, 4000), rng.normal(0, 0.2, 4000),
                                                  np.full(4000, 30.0)]))
    scale = position_scale_m(positions)
    assert scale.dtype == torch.float32
    assert abs(float(scale[0]) - 40.0) < 2.0 and float(scale[1]) == 1.0 and float(scale[2]) == 1.0


def test_cosine_schedule_runs_from_lr_to_the_floor() -> None:
    from fusionloc.reloc.run_config import TrainConfig
    from fusionloc.reloc.train import COSINE_FLOOR, epoch_lr

    cfg = TrainConfig(dataset="d", run_dir="r", lr=1e-3, epochs=10, lr_schedule="cosine")
    rates = [epoch_lr(cfg, e) for e in range(cfg.epochs)]
    assert rates[0] == pytest.approx(1e-3) and rates[-1] == pytest.approx(COSINE_FLOOR * 1e-3)
    assert all(a > b for a, b in zip(rates, rates[1:], strict=False))
    floor = COSINE_FLOOR * 1e-3
    assert rates[5] == pytest.approx(floor + (1e-3 - floor) * 0.5 * (1 + math.cos(math.pi * 5 / 9)))
    assert epoch_lr(TrainConfig(dataset="d", run_dir="r", lr=2e-4), 7) == 2e-4
    with pytest.raises(TrainingError, match="lr_schedule"):
        TrainConfig(dataset="d", run_dir="r", lr_schedule="step").validate()


def test_range_encodings_inverse_and_ring_gaps_filled_exactly_on_a_plane() -> None:
    from fusionloc.reloc.data import encode_range, fill_column_gaps

    # a ground plane seen by a pinhole camera: inverse depth 1/z = (v - cy) / (f h), affine in the row v
    height, width, f, h, cy = 64, 40, 50.0, 1.5, 20.0
    rows = np.arange(height, dtype=np.float32)[:, None]
    inverse_true = np.broadcast_to(np.clip((rows - cy) / (f * h), 0.0, None), (height, width)).astype(np.float32)
    rings = np.zeros((height, width), np.float32)
    rings[24:61:3] = np.divide(1.0, inverse_true[24:61:3])  # returns on every third row below the horizon (m)
    rings[39, 5] = 0.0  # one missing return: a 5-row gap in column 5, over the default limit of 4 at 64 rows
    inverse = encode_range(rings, "inverse")
    assert np.array_equal(inverse > 0, rings > 0)
    assert inverse[rings > 0] == pytest.approx(inverse_true[rings > 0], rel=1e-5)
    filled = encode_range(rings, "inverse-filled")
    inside = np.zeros((height, width), bool)
    inside[24:61] = True  # between the first and the last ring
    inside[37:42, 5] = False
    assert filled[inside] == pytest.approx(inverse_true[inside], rel=1e-4, abs=1e-6)
    assert not filled[~inside].any()  # nothing above the first ring, below the last, or in the wide gap
    assert fill_column_gaps(inverse, max_gap_px=6)[37:42, 5] == pytest.approx(inverse_true[37:42, 5], rel=1e-4)
    assert encode_range(rings, "metres") is rings
    metres = encode_range(rings, "metres-filled")
    assert metres[inside] == pytest.approx(1.0 / inverse_true[inside], rel=1e-4)
    assert np.array_equal(metres > 0, filled > 0)


def test_range_encoding_travels_from_the_config_to_the_samples(tmp_path: Path) -> None:
    from fusionloc.reloc.run_config import TrainConfig

    root = write_tiny_dataset(tmp_path / "d", {"train": 3}, size_wh=(80, 64))
    metres = compute_normalization(root, "train", "rgbd", (80, 64))
    inverse = compute_normalization(root, "train", "rgbd", (80, 64), range_encoding="inverse")
    assert inverse.mean[3] < metres.mean[3]  # 1/r of returns beyond 1 m is below r
    data = PoseDataset(root, "train", "rgbd", (80, 64), 64, inverse, train=False, range_encoding="inverse")
    assert data.reader.range_encoding == "inverse"
    with pytest.raises(TrainingError, match="range_encoding: expected one of"):
        TrainConfig(dataset="d", run_dir="r", resize=[80, 64], crop=64, range_encoding="log").validate()
    # train-reloc's parser stays free of the data module's imports, so it spells the choices out itself
    from fusionloc.reloc.data import RANGE_ENCODINGS
    from fusionloc.tools.train_reloc import build_parser

    flag = next(a for a in build_parser()._actions if "--range-encoding" in a.option_strings)
    assert tuple(flag.choices) == RANGE_ENCODINGS


def _blocks_scene(rng: np.random.Generator) -> np.ndarray:
    """(64,96,3) float32 in [0, 1]: flat rectangles of random colours on a flat background."""
    image = np.full((64, 96, 3), 0.4, np.float32)
    for _ in range(6):
        r, c = rng.integers(0, 48), rng.integers(0, 80)
        image[r:r + rng.integers(8, 16), c:c + rng.integers(8, 16)] = rng.uniform(0.0, 1.0, 3)
    return image


def test_gradient_encoding_keeps_edges_under_other_light_and_colours() -> None:
    from fusionloc.reloc.data import GRADIENT_FLOOR, encode_colour

    rng = np.random.default_rng(3)
    scene = _blocks_scene(rng)
    assert encode_colour(scene, "rgb") is scene
    with pytest.raises(TrainingError, match="colour_encoding: expected one of"):
        encode_colour(scene, "hsv")
    # another light: a gain and an offset per channel, as exposure and the colour of the sun change
    relit = np.clip(scene * np.float32([0.6, 0.7, 0.5]) + np.float32(0.1), 0.0, 1.0)
    a, b = encode_colour(scene, "gradient"), encode_colour(relit, "gradient")
    assert a.shape == (64, 96, 3) and a.dtype == np.float32
    edges = a[..., 2] > 0.5
    assert edges.mean() > 0.05
    # the orientation of every edge is kept, and its normalised strength nearly so
    dir_a = a[..., :2][edges] / a[..., 2][edges, None]
    dir_b = b[..., :2][edges] / np.maximum(b[..., 2][edges, None], 1e-6)
    assert np.median(np.sum(dir_a * dir_b, axis=1)) > 0.99
    assert np.median(np.abs(a[..., 2] - b[..., 2])[edges] / a[..., 2][edges]) < 0.05
    # while the raw contrast of the same edges moved by a third
    from fusionloc.calib.edges import sobel_magnitude
    raw_a, raw_b = sobel_magnitude(scene.mean(axis=2)), sobel_magnitude(relit.mean(axis=2))
    assert np.median(np.abs(raw_a - raw_b)[edges] / raw_a[edges]) > 0.25
    # flat areas stay near zero: away from any edge the gradient is 0 and the floor keeps it finite
    assert np.abs(a[~edges]).max() < 1.0 and np.isfinite(a).all() and GRADIENT_FLOOR > 0
    # a vertical step: a horizontal gradient only, of the step's sign
    step = np.zeros((16, 16, 3), np.float32)
    step[:, 8:] = 1.0
    g = encode_colour(step, "gradient")
    assert (g[:, 7:9, 0] > 0.5).all() and np.abs(g[..., 1]).max() < 1e-6


def _black_body_rgb(temperature_k: float, peaks_nm: tuple[float, float, float]) -> np.ndarray:
    """Relative radiance (3,) of a black body at the camera's R, G, B peak wavelengths (Wien's approximation)."""
    lam = np.array(peaks_nm) * 1e-9
    radiance = lam ** -5.0 * np.exp(-1.4388e-2 / (lam * temperature_k))
    return (radiance / radiance.max()).astype(np.float32)


def test_invariant_encoding_removes_shadows_shading_and_the_colour_of_daylight() -> None:
    from fusionloc.reloc.data import INVARIANT_PEAKS_NM, encode_colour

    rng = np.random.default_rng(5)
    albedo = 0.15 + 0.8 * _blocks_scene(rng)
    # sun (5 500 K) on the left with shading that falls off across the image, a cast shadow lit by the
    # sky alone (12 000 K, a fifth as bright) over the right half, then a power-law gamma
    sun, sky = _black_body_rgb(5500, INVARIANT_PEAKS_NM), 0.2 * _black_body_rgb(12000, INVARIANT_PEAKS_NM)
    shading = np.linspace(1.0, 0.5, 96, dtype=np.float32)[None, :, None]
    light = np.where(np.arange(96)[None, :, None] < 48, sun * shading, sky).astype(np.float32)
    image = (albedo * light) ** np.float32(1 / 2.2)
    under_other_sun = (albedo * 0.8 * _black_body_rgb(4000, INVARIANT_PEAKS_NM)) ** np.float32(1 / 2.2)
    a, b = encode_colour(image, "invariant"), encode_colour(under_other_sun, "invariant")
    assert a.shape == (64, 96, 3) and a.dtype == np.float32 and np.isfinite(a).all()
    # I is the same under every light up to one constant, so its normalised gradient is the same
    assert np.abs(a - b).max() < 1e-3
    assert (a[..., 2] > 0.5).mean() > 0.05  # the blocks' own edges are in it
    # the shadow's edge (columns 47-48) is gone where the albedo is one colour around it (the 3x3 Sobel
    # and the 9-px mean of rows r-4..r+4), while the grey image's normalised gradient has an edge there
    flat = np.all(np.abs(albedo[:, 42:54] - albedo[:, 47:48]) < 1e-6, axis=(1, 2))
    same = np.array([flat[max(r - 4, 0):r + 5].all() for r in range(64)])
    assert same.sum() > 20
    assert np.abs(a[same, 47:49]).max() < 1e-2
    assert np.min(encode_colour(image, "gradient")[same, 47:49, 2].max(axis=1)) > 1.0


def test_colour_encoding_travels_from_the_config_to_the_samples(tmp_path: Path) -> None:
    from fusionloc.reloc.data import COLOUR_ENCODINGS
    from fusionloc.reloc.run_config import TrainConfig
    from fusionloc.tools.train_reloc import build_parser

    root = write_tiny_dataset(tmp_path / "d", {"train": 3}, size_wh=(80, 64))
    rgb = compute_normalization(root, "train", "rgbd", (80, 64))
    gradient = compute_normalization(root, "train", "rgbd", (80, 64), colour_encoding="gradient")
    assert gradient.mean[3] == pytest.approx(rgb.mean[3])  # the range channel is not touched
    assert np.abs(gradient.mean[:2]).max() < np.abs(rgb.mean[:2]).min()  # signed gradients centre near 0
    data = PoseDataset(root, "train", "rgbd", (80, 64), 64, gradient, train=False, colour_encoding="gradient")
    assert data.reader.colour_encoding == "gradient"
    invariant = compute_normalization(root, "train", "rgbd", (80, 64), colour_encoding="invariant")
    assert invariant.mean[3] == pytest.approx(rgb.mean[3])
    assert np.abs(invariant.mean[:2]).max() < np.abs(rgb.mean[:2]).min()
    with pytest.raises(TrainingError, match="colour_encoding: expected one of"):
        TrainConfig(dataset="d", run_dir="r", resize=[80, 64], crop=64, colour_encoding="hsv").validate()
    with pytest.raises(TrainingError, match="color_jitter, shadows: .*'gradient' has none"):
        TrainConfig(dataset="d", run_dir="r", resize=[80, 64], crop=64, colour_encoding="gradient",
                    color_jitter=0.3).validate()
    from fusionloc.tools.retrieve_poses import build_parser as retrieval_parser

    for parser in (build_parser(), retrieval_parser()):  # both spell the choices out, free of the data module
        flag = next(a for a in parser._actions if "--colour-encoding" in a.option_strings)
        assert tuple(flag.choices) == COLOUR_ENCODINGS
