"""The cell softmax (runtime/softmax.py): dense equals the reference, sparse equals dense, the integer test is safe."""

import numpy as np
import pytest
from conftest import quantized

from superpoint_dpu.core.contract import PostprocessConfig
from superpoint_dpu.runtime.postprocess import postprocess
from superpoint_dpu.runtime.reference import (
    reference_softmax,
)
from superpoint_dpu.runtime.softmax import cell_probabilities, channel_major, surviving_cells


def test_softmax_matches_reference(real_outputs):
    for out in real_outputs:
        semi = out["semi"][0]
        hc, wc, _ = semi.shape
        cells, probs = cell_probabilities(semi.reshape(-1, 65), None, 0.015, sparse=False)
        ref = reference_softmax(np.transpose(semi, (2, 0, 1)))[:-1].reshape(64, -1)
        np.testing.assert_allclose(probs, ref, rtol=2e-6, atol=1e-9)


def test_sparse_equals_dense_exactly(real_outputs):
    for out in real_outputs:
        dense = postprocess(out, {}, PostprocessConfig(softmax="ps", max_keypoints=None))
        sparse = postprocess(out, {}, PostprocessConfig(softmax="ps-sparse", max_keypoints=None))
        np.testing.assert_array_equal(dense.keypoints, sparse.keypoints)
        np.testing.assert_array_equal(dense.scores, sparse.scores)
        np.testing.assert_array_equal(dense.descriptors, sparse.descriptors)
        assert 0.0 < sparse.cells_evaluated < 0.6 and dense.cells_evaluated == 1.0


@pytest.mark.parametrize("fix_point", [2, 3, 4])
@pytest.mark.parametrize("threshold", [0.001, 0.015, 0.1])
def test_sparse_equals_dense_on_int8_logits(real_outputs, fix_point, threshold):
    for out in real_outputs:
        q = {"semi": quantized(out["semi"], fix_point), "desc": quantized(out["desc"], 3)}
        fps = {"semi": fix_point, "desc": 3}
        dense = postprocess(q, fps, PostprocessConfig(softmax="ps", threshold=threshold, max_keypoints=None))
        sparse = postprocess(q, fps, PostprocessConfig(softmax="ps-sparse", threshold=threshold, max_keypoints=None))
        np.testing.assert_array_equal(dense.keypoints, sparse.keypoints)
        np.testing.assert_array_equal(dense.scores, sparse.scores)
        assert sparse.cells_evaluated < 1.0


def test_integer_cell_test_never_drops_a_point(real_outputs):
    semi = quantized(real_outputs[0]["semi"], 3)[0].reshape(-1, 65)
    _, probs = cell_probabilities(semi, 3, 0.015, sparse=False)
    holding = np.flatnonzero((probs >= np.float32(0.015)).any(axis=0))
    kept = surviving_cells(channel_major(semi), 3, 0.015)
    assert set(holding) <= set(kept)
