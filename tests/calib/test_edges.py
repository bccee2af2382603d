import cv2
import numpy as np
import pytest

from fusionloc.calib.edges import chessboard_max_decay, edge_distance_image, inverse_distance_transform, sobel_edges
from fusionloc.errors import InputError


def brute_force_idt(E, alpha, gamma):
    h, w = E.shape
    rows, cols = np.mgrid[0:h, 0:w]
    D = np.zeros_like(E, dtype=np.float64)
    for i in range(h):
        for j in range(w):
            dist = np.maximum(np.abs(rows - i), np.abs(cols - j))
            D[i, j] = alpha * E[i, j] + (1 - alpha) * np.max(E * gamma**dist)
    return D


@pytest.mark.parametrize("gamma", [0.98, 0.7])
def test_idt_matches_brute_force(gamma):
    rng = np.random.default_rng(1)
    E = rng.random((13, 17)).astype(np.float32) * (rng.random((13, 17)) < 0.1)
    D = inverse_distance_transform(E, alpha=1 / 3, gamma=gamma)
    np.testing.assert_allclose(D, brute_force_idt(E.astype(np.float64), 1 / 3, gamma), rtol=1e-5, atol=1e-7)


def iterated_dilation_decay(E, gamma):
    """The former O(H W d) implementation: M <- max(M, gamma * dilate3x3(M)) until nothing grows."""
    current = E.astype(np.float32).copy()
    spread = np.empty_like(current)
    while True:
        cv2.dilate(current, np.ones((3, 3), np.uint8), dst=spread, borderType=cv2.BORDER_CONSTANT, borderValue=0.0)
        spread *= np.float32(gamma)
        if not (spread > current).any():
            return current
        np.maximum(current, spread, out=current)


@pytest.mark.parametrize("shape", [(48, 64), (1, 40), (40, 1), (97, 53)])
@pytest.mark.parametrize("density", [0.002, 0.05, 1.0])
def test_two_pass_decay_equals_iterated_dilation_bit_for_bit(shape, density):
    rng = np.random.default_rng(shape[0] * 1000 + shape[1])
    for gamma in (0.98, 0.6):
        E = (rng.random(shape) * (rng.random(shape) < density)).astype(np.float32)
        np.testing.assert_array_equal(chessboard_max_decay(E, gamma), iterated_dilation_decay(E, gamma))


def test_edge_distance_image_of_a_real_image_equals_the_former_one(kitti_dir):
    image = cv2.imread(str(kitti_dir / "image_2" / "000001.png"), cv2.IMREAD_COLOR)
    E = sobel_edges(image)
    former = (np.float32(1 / 3) * E + np.float32(2 / 3) * iterated_dilation_decay(E, 0.98)).astype(np.float32)
    np.testing.assert_array_equal(edge_distance_image(image, 1 / 3, 0.98), former)


def test_single_edge_decays_with_chessboard_distance():
    E = np.zeros((21, 21), np.float32)
    E[10, 10] = 1.0
    M = chessboard_max_decay(E, 0.9)
    assert M[10, 10] == 1.0
    assert M[0, 0] == pytest.approx(0.9**10, rel=1e-5)
    assert M[10, 17] == pytest.approx(0.9**7, rel=1e-5)
    assert M[3, 15] == pytest.approx(0.9**7, rel=1e-5)


def test_sobel_edges_of_a_step_image():
    image = np.zeros((20, 30), np.uint8)
    image[:, 15:] = 200
    E = sobel_edges(image)
    assert E.max() == pytest.approx(1.0)
    assert set(np.unique(np.nonzero(E > 0.5)[1])) <= {14, 15}
    D = edge_distance_image(np.dstack([image] * 3))
    assert D.shape == (20, 30) and D[:, 0].max() < D[:, 14].min()


def test_bad_inputs():
    with pytest.raises(InputError, match="gamma"):
        chessboard_max_decay(np.zeros((3, 3)), 1.5)
    with pytest.raises(InputError, match="alpha"):
        inverse_distance_transform(np.zeros((3, 3)), alpha=2.0)
    with pytest.raises(InputError, match="edges"):
        chessboard_max_decay(np.zeros((3, 3, 3)))
