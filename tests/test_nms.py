"""The fast NMS (runtime/nms.py) equals the plain greedy reference, on real heatmaps and random points."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from superpoint_dpu.runtime.nms import nms
from superpoint_dpu.runtime.reference import (
    reference_heatmap,
    reference_nms,
    reference_softmax,
)


def _heatmap(outputs):
    semi = outputs["semi"][0]
    return reference_heatmap(reference_softmax(np.transpose(semi, (2, 0, 1)))[:-1]).astype(np.float32)


@pytest.mark.parametrize("radius", [1, 2, 4, 6])
@pytest.mark.parametrize("threshold", [0.005, 0.015])
def test_nms_equals_greedy_reference_on_real_heatmaps(real_outputs, radius, threshold):
    for out in real_outputs:
        heat = _heatmap(out)
        ys, xs = np.nonzero(heat >= np.float32(threshold))
        scores = heat[ys, xs]
        fast = nms(ys, xs, scores, heat.shape, radius)
        slow = reference_nms(ys, xs, scores, heat.shape, radius)
        assert len(fast) > 20
        np.testing.assert_array_equal(fast, slow)


def test_nms_with_many_ties_equals_reference(real_outputs):
    # Coarsely quantised scores (as from int8 logits) tie often: the tie rule must match too.
    heat = np.round(_heatmap(real_outputs[0]) * 50) / 50
    ys, xs = np.nonzero(heat >= 0.02)
    scores = heat[ys, xs].astype(np.float32)
    assert len(np.unique(scores)) < len(scores) / 10
    np.testing.assert_array_equal(nms(ys, xs, scores, heat.shape, 4), reference_nms(ys, xs, scores, heat.shape, 4))


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 400), st.integers(0, 5), st.integers(0, 2**31 - 1), st.booleans())
def test_nms_equals_greedy_reference_on_random_points(n, radius, seed, ties):
    rng = np.random.default_rng(seed)
    h, w = 37, 53
    flat = rng.choice(h * w, size=min(n, h * w), replace=False)
    ys, xs = np.divmod(flat, w)
    scores = rng.integers(1, 4, len(flat)).astype(np.float32) if ties else rng.random(len(flat)).astype(np.float32)
    np.testing.assert_array_equal(nms(ys, xs, scores, (h, w), radius), reference_nms(ys, xs, scores, (h, w), radius))
