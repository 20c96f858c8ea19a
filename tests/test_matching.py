import numpy as np
import pytest
from conftest import BOAT

from superpoint_dpu.evaluation.homography import HomographyError, match_precision, read_homography, warp_points
from superpoint_dpu.runtime.matching import match_descriptors


def _unit(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_mutual_nearest_neighbours_on_a_permutation():
    rng = np.random.default_rng(0)
    d1 = _unit(rng.standard_normal((50, 256)).astype(np.float32))
    perm = rng.permutation(50)
    d2 = _unit(d1[perm] + 0.01 * rng.standard_normal((50, 256)).astype(np.float32))
    m = match_descriptors(d1, d2)
    assert len(m) == 50
    np.testing.assert_array_equal(perm[m.pairs[:, 1]], m.pairs[:, 0])


def test_mutual_check_ratio_and_distance():
    d1 = np.array([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0]], np.float32)
    d2 = np.array([[1.0, 0.0], [0.0, 1.0]], np.float32)
    m = match_descriptors(d1, d2)
    assert m.pairs.tolist() == [[0, 0], [2, 1]]  # row 1 also likes d2[0] but is not its nearest
    assert len(match_descriptors(d1, d2, mutual=False)) == 3
    assert match_descriptors(d1, d2, max_distance=0.05).pairs.tolist() == [[0, 0], [2, 1]]
    assert len(match_descriptors(d1[1:2], d2, mutual=False, max_distance=0.1)) == 0
    d3 = np.array([[1.0, 0.1], [1.0, -0.1]], np.float32)
    assert len(match_descriptors(d1[:1], d3, ratio=0.8)) == 0  # ambiguous
    assert len(match_descriptors(d1[:1], d2, ratio=0.8)) == 1
    assert len(match_descriptors(d1[:1], d2[:1], ratio=0.8)) == 0  # no second neighbour


def test_empty_and_mismatched_inputs():
    assert len(match_descriptors(np.zeros((0, 256)), np.ones((3, 256)))) == 0
    with pytest.raises(ValueError, match="same D"):
        match_descriptors(np.ones((2, 128)), np.ones((3, 256)))


def test_homography_helpers(tmp_path):
    h = np.array([[1, 0, 5], [0, 1, -2], [0, 0, 1]], float)
    np.testing.assert_allclose(warp_points([[0, 0], [10, 10]], h), [[5, -2], [15, 8]])
    kp1 = np.array([[0, 0], [10, 10], [20, 20]], float)
    kp2 = np.array([[5, -2], [15.5, 8], [0, 0]], float)
    prec = match_precision(kp1, kp2, np.array([[0, 0], [1, 1], [2, 2]]), h)
    assert prec == {"precision@1px": pytest.approx(2 / 3), "precision@3px": pytest.approx(2 / 3)}
    bad = tmp_path / "H"
    bad.write_text("1 2 3")
    with pytest.raises(HomographyError, match="9 finite numbers"):
        read_homography(bad)


def test_shipped_pair_matches_with_high_precision(boat_features):
    f1, f2 = boat_features
    m = match_descriptors(f1.descriptors, f2.descriptors)
    prec = match_precision(f1.keypoints, f2.keypoints, m.pairs, read_homography(BOAT / "H_1_2"))
    assert len(m) > 300
    assert prec["precision@3px"] >= 0.7, prec
