import cv2
import numpy as np
import pytest

from fusionloc.calib.camera import pinhole
from fusionloc.calib.edge_score import EdgeScorer, make_edge_frame
from fusionloc.calib.transforms import from_rotvec, transform_points
from fusionloc.errors import InputError

CAMERA = pinhole(200, 150, 180.0, 180.0, 99.5, 74.5, (-0.2, 0.05, 0.001, -0.001, 0.0))
T = from_rotvec([0.02, -0.01, 0.03], [0.1, -0.05, 0.2])


def test_score_equals_direct_sum_through_the_distortion_model():
    rng = np.random.default_rng(0)
    D = cv2.GaussianBlur(rng.random((150, 200)).astype(np.float32), (0, 0), 4.0)
    P_cam = np.column_stack([rng.uniform(-2, 2, 500), rng.uniform(-1.5, 1.5, 500), rng.uniform(2, 6, 500)])
    P = transform_points(np.linalg.inv(T), P_cam)
    X = rng.uniform(0.1, 2.0, 500)
    scorer = EdgeScorer([make_edge_frame(P, X, D, CAMERA, centre=False)], CAMERA)
    uv = CAMERA.project(P_cam)
    inner = (uv[:, 0] > 15) & (uv[:, 0] < 185) & (uv[:, 1] > 15) & (uv[:, 1] < 135)
    map_u = uv[inner, 0].astype(np.float32).reshape(1, -1)
    map_v = uv[inner, 1].astype(np.float32).reshape(1, -1)
    direct = cv2.remap(D, map_u, map_v, cv2.INTER_LINEAR).ravel()
    inner_scorer = EdgeScorer([make_edge_frame(P[inner], X[inner], D, CAMERA, centre=False)], CAMERA)
    assert inner_scorer.score(T) == pytest.approx(float(direct @ X[inner]), rel=2e-3)
    assert scorer.score(T) > 0


def test_min_weight_and_bad_inputs():
    frame = make_edge_frame(np.ones((3, 3)), [0.0, 0.5, 1.0], np.zeros((150, 200)), CAMERA, min_weight=0.2)
    assert len(frame.points_lidar) == 2
    with pytest.raises(InputError, match="distance image: expected 200x150"):
        make_edge_frame(np.ones((3, 3)), np.ones(3), np.zeros((10, 10)), CAMERA)
    with pytest.raises(InputError, match="edge weights"):
        make_edge_frame(np.ones((3, 3)), np.ones(2), np.zeros((150, 200)), CAMERA)
    with pytest.raises(InputError, match="no frames"):
        EdgeScorer([], CAMERA)


def test_frames_of_every_size_sample_as_each_frame_alone():
    """Frames of 0, 1, one remap row and more points share one remap layout; each samples its own
    distance image exactly as it would alone (sample_bilinear), 0 outside the image and behind."""
    from fusionloc.calib.edge_score import sample_bilinear

    rng = np.random.default_rng(1)
    frames = []
    for n in (1024, 0, 1, 2500, 7):
        D = cv2.GaussianBlur(rng.random((150, 200)).astype(np.float32), (0, 0), 3.0)
        P_cam = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(-1, 6, n)])
        frames.append(make_edge_frame(transform_points(np.linalg.inv(T), P_cam), rng.uniform(0.1, 1, n), D, CAMERA))
    scorer = EdgeScorer(frames, CAMERA)
    u, v = scorer.pixels(T)
    samples = scorer.samples(T)
    assert samples.shape == (scorer.n_points,) and np.count_nonzero(samples == 0) > 0
    for i, frame in enumerate(frames):
        a, b = scorer.bounds[i], scorer.bounds[i + 1]
        if b > a:  # remap takes no empty map
            np.testing.assert_array_equal(samples[a:b], sample_bilinear(frame.distance_image, u[a:b], v[a:b]))
    np.testing.assert_allclose(scorer.frame_scores(T), [float(samples[scorer.bounds[i]:scorer.bounds[i + 1]]
                               @ f.weights) for i, f in enumerate(frames)], rtol=1e-5, atol=1e-6)
