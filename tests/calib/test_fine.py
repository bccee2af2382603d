import cv2
import numpy as np
import pytest

from fusionloc.calib.camera import pinhole
from fusionloc.calib.edge_score import EdgeScorer, make_edge_frame
from fusionloc.calib.edges import edge_distance_image
from fusionloc.calib.fine import AXES, FineConfig, refine
from fusionloc.calib.transforms import from_rotvec, perturb, to_rotvec, transform_error, transform_points
from fusionloc.errors import CalibrationError, InputError

CAMERA = pinhole(320, 240, 260.0, 260.0, 159.5, 119.5, (-0.05, 0.01, 0.0, 0.0, 0.0))
T_CAM_LIDAR = from_rotvec(np.array([-1.2, 1.2, -1.2]) / np.sqrt(3) * 2.094, [0.05, -0.1, 0.02])


def synthetic_frame(rng, n_quads=12, clutter=0):
    """Random bright 3-D quads in front of the camera: the image shows them filled (step edges,
    plus clutter lines when asked); the LiDAR edge points sample their outlines."""
    image = np.zeros((CAMERA.height, CAMERA.width), np.uint8)
    outline_cam = []
    for _ in range(n_quads):
        centre = np.array([rng.uniform(-3, 3), rng.uniform(-2, 2), rng.uniform(3, 9)])
        axes = from_rotvec(rng.normal(0, 0.4, 3))[:3, :3] @ np.diag([rng.uniform(0.3, 1.0), rng.uniform(0.3, 1.0), 0])
        corners = centre + np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]) @ axes.T
        t = np.linspace(0, 1, 40, endpoint=False)[:, None]
        outline = np.concatenate([corners[i] + t * (corners[(i + 1) % 4] - corners[i]) for i in range(4)])
        uv = CAMERA.project(outline)
        if not np.isfinite(uv).all():
            continue
        cv2.fillPoly(image, [np.round(uv * 4).astype(np.int32)], int(rng.integers(80, 255)), cv2.LINE_AA, shift=2)
        outline_cam.append(outline)
    for _ in range(clutter):
        a = rng.uniform([0, 0], [CAMERA.width, CAMERA.height]).astype(int)
        b = rng.uniform([0, 0], [CAMERA.width, CAMERA.height]).astype(int)
        cv2.line(image, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), 255, 2)
    points_lidar = transform_points(np.linalg.inv(T_CAM_LIDAR), np.concatenate(outline_cam))
    weights = rng.uniform(0.5, 2.0, len(points_lidar))
    return make_edge_frame(points_lidar, weights, edge_distance_image(np.dstack([image] * 3)), CAMERA)


@pytest.mark.parametrize("clutter", [0, 15])
def test_refine_recovers_the_extrinsic(clutter):
    rng = np.random.default_rng(clutter)
    scorer = EdgeScorer([synthetic_frame(rng, clutter=clutter) for _ in range(3)], CAMERA)
    start = perturb(T_CAM_LIDAR, np.radians([1.0, -0.8, 0.6]), [0.04, -0.03, 0.05])
    result = refine(scorer, start, FineConfig(search_deg=2.0, search_cm=10.0))
    rot_deg, trans_m = transform_error(result.T_cam_lidar, T_CAM_LIDAR)
    assert rot_deg < 0.2 and trans_m < 0.03
    assert result.score > result.start_score
    assert result.frame_scores.shape == (3,)
    assert set(result.uncertainty) == {"rot_x_deg", "rot_y_deg", "rot_z_deg", "trans_x_cm", "trans_y_cm", "trans_z_cm"}


def test_the_search_box_is_absolute_and_its_bound_is_named(caplog):
    rng = np.random.default_rng(3)
    scorer = EdgeScorer([synthetic_frame(rng) for _ in range(3)], CAMERA)
    start = perturb(T_CAM_LIDAR, np.radians([0.3, -0.2, 0.2]), [0.08, -0.02, 0.0])  # 8 cm off, box 5 cm
    with caplog.at_level("WARNING"):
        boxed = refine(scorer, start, FineConfig(search_deg=1.0, search_cm=5.0, rounds=4))
    moved_m = abs(boxed.T_cam_lidar[0, 3] - start[0, 3])
    assert moved_m <= 0.0505  # re-centred rounds stay inside +-5 cm of the start
    assert "trans_x_cm" in boxed.at_bound
    assert any("search box's bound along" in r.getMessage() and "trans_x_cm" in r.getMessage() for r in caplog.records)
    wide = refine(scorer, start, FineConfig(search_deg=1.0, search_cm=10.0, rounds=4))
    assert abs(wide.T_cam_lidar[0, 3] - T_CAM_LIDAR[0, 3]) < 0.02 and "trans_x_cm" not in wide.at_bound
    with pytest.raises(InputError, match="rounds"):
        FineConfig(rounds=0)


def axis_errors(T_est, T_true):
    """(6,) the error of T_est per axis (deg, cm) in the parametrisation of the search: T_true = Exp(e) T_est."""
    rotvec, t = to_rotvec(T_true @ np.linalg.inv(T_est))
    return np.concatenate([np.degrees(rotvec), t * 100])


def test_uncertainty_covers_the_truth():
    # reporting cases: seeds 110-115 (the drop k = 0.05 was chosen on seeds 100-109 of the same kind and KITTI)
    z, sigmas = [], []
    config = FineConfig(search_deg=1.0, search_cm=5.0, joint_rotation_steps=5, levels=3)
    for seed in range(10, 16):
        rng = np.random.default_rng(100 + seed)
        frames = [synthetic_frame(rng, n_quads=int(rng.integers(4, 12)), clutter=(0, 10)[seed % 2])
                  for _ in range(2 + seed % 3)]
        start = perturb(T_CAM_LIDAR, np.radians(rng.uniform(-0.5, 0.5, 3)), rng.uniform(-0.025, 0.025, 3))
        result = refine(EdgeScorer(frames, CAMERA), start, config)
        sigma = np.array([result.uncertainty[a] for a in AXES])
        z.append(np.abs(axis_errors(result.T_cam_lidar, T_CAM_LIDAR)) / sigma)
        sigmas.append(sigma)
    assert np.mean(np.concatenate(z) <= 3.0) >= 0.9
    # not capped by the search: the former bootstrap could never exceed 0.086 deg / 0.43 cm
    assert np.max(np.array(sigmas)[:, 3:]) > 0.43


def test_flat_landscape_is_refused():
    rng = np.random.default_rng(5)
    frame = synthetic_frame(rng)
    uv = CAMERA.project(transform_points(T_CAM_LIDAR, frame.points_lidar.astype(np.float64)))
    central = (np.abs(uv[:, 0] - 160) < 60) & (np.abs(uv[:, 1] - 120) < 40)
    flat = make_edge_frame(frame.points_lidar[central], frame.weights[central],
                           np.ones((CAMERA.height, CAMERA.width), np.float32), CAMERA, centre=False)
    with pytest.raises(CalibrationError, match="flat"):
        refine(EdgeScorer([flat], CAMERA), T_CAM_LIDAR)


def test_no_point_in_view_is_refused():
    rng = np.random.default_rng(6)
    frame = synthetic_frame(rng)
    behind = from_rotvec([0.0, np.pi, 0.0]) @ T_CAM_LIDAR
    with pytest.raises(CalibrationError, match="no LiDAR edge point projects into the images"):
        refine(EdgeScorer([frame], CAMERA), behind)


def test_bootstrap_uncertainty_over_frames():
    rng = np.random.default_rng(8)
    scorer = EdgeScorer([synthetic_frame(rng) for _ in range(3)], CAMERA)
    result = refine(scorer, T_CAM_LIDAR, FineConfig(search_deg=0.5, search_cm=2.0, bootstrap=3,
                                                    joint_rotation_steps=3))
    values = np.array(list(result.uncertainty.values()))
    assert np.all(np.isfinite(values)) and np.all(values >= 0) and values[:3].max() < 0.5


class _TwoPeaks:
    """A score with a low peak (0.5, width 0.15) at the start and a higher one (1.0, width ``width``) at
    ``high``, in units of the box's half-widths."""

    def __init__(self, high: tuple[float, ...] = (0.0, 0.0, 0.0, 0.6, -0.6, 0.0), width: float = 0.25) -> None:
        self.scorer = type("OneFrame", (), {"frames": [None]})()
        self.T_start = np.eye(4)
        self.evaluations = 0
        self.pixel_step = np.array([0.06] * 3 + [1.0] * 3)
        self.high = np.array(high)
        self.width = width

    def __call__(self, delta: np.ndarray) -> float:
        self.evaluations += 1
        scaled = np.asarray(delta) / np.array([2.0] * 3 + [10.0] * 3)
        return float(0.5 * np.exp(-np.sum(scaled ** 2) / (2 * 0.15 ** 2))
                     + np.exp(-np.sum((scaled - self.high) ** 2) / (2 * self.width ** 2)))


def test_restarts_leave_a_lower_optimum_for_the_highest():
    from fusionloc.calib.fine import _search_with_restarts

    half = np.array([2.0] * 3 + [10.0] * 3)
    alone, alone_score = _search_with_restarts(_TwoPeaks(), FineConfig(restarts=0, near_restarts=0), half,
                                               np.random.default_rng(0))
    np.testing.assert_allclose(alone, 0.0, atol=0.05)  # the start's own search stays on its peak
    best, best_score = _search_with_restarts(_TwoPeaks(), FineConfig(restarts=5, near_restarts=0), half,
                                             np.random.default_rng(0))
    np.testing.assert_allclose(best, [0, 0, 0, 6.0, -6.0, 0], atol=0.05)
    assert best_score > alone_score
    with pytest.raises(InputError, match="restarts"):
        FineConfig(restarts=-1)
    with pytest.raises(InputError, match="near_restarts"):
        FineConfig(near_restarts=-1)


def _near_peak() -> _TwoPeaks:
    """The higher peak narrow and beside the start's, off two axes at once."""
    return _TwoPeaks(high=(0.0, 0.0, 0.0, 0.2, 0.2, 0.0), width=0.06)


def test_restarts_around_the_first_optimum_find_a_higher_peak_beside_it():
    from fusionloc.calib.fine import _search_with_restarts

    half = np.array([2.0] * 3 + [10.0] * 3)
    config = FineConfig(restarts=0, near_restarts=5)
    _, alone_score = _search_with_restarts(_near_peak(), FineConfig(restarts=0, near_restarts=0), half,
                                           np.random.default_rng(0))
    found = [_search_with_restarts(_near_peak(), config, half, np.random.default_rng(seed)) for seed in range(8)]
    assert all(score >= alone_score for _, score in found)  # never lower than the start's own search
    higher = [delta for delta, score in found if score > 1.0]
    assert len(higher) >= 2
    for delta in higher:
        np.testing.assert_allclose(delta, [0, 0, 0, 2.0, 2.0, 0], atol=0.1)


class _Valley:
    """A peak at ``peak`` (deg, cm) at the end of a narrow valley where yaw and a lateral shift move the
    image alike (pixel steps 0.06 deg and 1 cm): across the valley the score falls 400x faster."""

    def __init__(self, peak: np.ndarray) -> None:
        self.pixel_step = np.array([0.06] * 3 + [1.0] * 3)
        self.peak = peak
        self.evaluations = 0

    def __call__(self, delta: np.ndarray) -> float:
        self.evaluations += 1
        y = (np.asarray(delta) - self.peak) / self.pixel_step
        along, across = (y[1] + y[3]) / np.sqrt(2), (y[1] - y[3]) / np.sqrt(2)
        return float(-(along ** 2) - 400.0 * across ** 2 - np.sum(y[[0, 2, 4, 5]] ** 2))


def test_the_local_search_follows_a_rotation_translation_valley_to_its_peak():
    from fusionloc.calib.fine import _local

    peak = np.array([0.0, 0.12, 0.0, 2.0, 0.0, 0.0])
    start = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # in the valley, 2.8 px from the peak along it
    half = np.array([2.0] * 3 + [10.0] * 3)
    valley = _Valley(peak)
    best, value = _local(valley, start, FineConfig(), half)
    np.testing.assert_allclose(best / valley.pixel_step, peak / valley.pixel_step, atol=0.05)
    assert value > valley(start)
