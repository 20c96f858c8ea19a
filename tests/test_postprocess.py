"""The fast post-processing equals the plain reference algorithm, on real network outputs."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from conftest import quantized
from superpoint_dpu.runtime.descriptors import sample_descriptors
from superpoint_dpu.runtime.errors import BackendError, ConfigError
from superpoint_dpu.runtime.nms import nms
from superpoint_dpu.runtime.postprocess import PostprocessConfig, candidates, postprocess
from superpoint_dpu.runtime.reference import (reference_heatmap, reference_nms, reference_postprocess,
                                              reference_sample, reference_softmax)
from superpoint_dpu.runtime.softmax import cell_probabilities, surviving_cells, channel_major


def _heatmap(outputs):
    semi = outputs["semi"][0]
    return reference_heatmap(reference_softmax(np.transpose(semi, (2, 0, 1)))[:-1]).astype(np.float32)


def test_softmax_matches_reference(real_outputs):
    for out in real_outputs:
        semi = out["semi"][0]
        hc, wc, _ = semi.shape
        cells, probs = cell_probabilities(semi.reshape(-1, 65), None, 0.015, sparse=False)
        ref = reference_softmax(np.transpose(semi, (2, 0, 1)))[:-1].reshape(64, -1)
        np.testing.assert_allclose(probs, ref, rtol=2e-6, atol=1e-9)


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


def test_sampling_matches_per_point_reference(real_outputs):
    rng = np.random.default_rng(0)
    desc = real_outputs[0]["desc"][0]
    h, w = desc.shape[0] * 8, desc.shape[1] * 8
    # Integer pixels as the detector gives, sub-pixel ones, and points on and past the map edges.
    xy = np.concatenate([rng.integers(0, [w, h], (200, 2)), rng.random((200, 2)) * [w, h],
                         [[0, 0], [w - 1, h - 1], [3.5, 3.5], [w - 4.5, 0], [-2, h + 3]]]).astype(np.float32)
    fast = sample_descriptors(desc, xy)
    slow = reference_sample(np.transpose(desc, (2, 0, 1)), xy)
    np.testing.assert_allclose(fast, slow, atol=2e-6)
    np.testing.assert_allclose(np.linalg.norm(fast, axis=1), 1.0, atol=1e-5)
    # int8 maps (the DPU's) give the same directions as their float values
    q = quantized(desc, 3)
    np.testing.assert_allclose(sample_descriptors(q, xy), sample_descriptors(q.astype(np.float32) / 8, xy), atol=1e-6)


@pytest.mark.parametrize("max_keypoints", [1000, 50, None])
def test_whole_postprocess_equals_reference(real_outputs, max_keypoints):
    for out in real_outputs:
        ref_kp, ref_scores, ref_desc = reference_postprocess(out["semi"][0], out["desc"][0],
                                                             max_keypoints=max_keypoints)
        for mode in ("ps", "ps-sparse"):
            det = postprocess(out, {}, PostprocessConfig(softmax=mode, max_keypoints=max_keypoints))
            np.testing.assert_array_equal(det.keypoints, ref_kp)
            np.testing.assert_allclose(det.scores, ref_scores, rtol=2e-6)
            np.testing.assert_allclose(det.descriptors, ref_desc, atol=2e-6)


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


def test_depth_to_space_positions(real_outputs):
    # A point found in cell (m, n), channel i*8+j must sit at pixel (8m+i, 8n+j).
    semi = np.full((1, 2, 3, 65), -10.0, np.float32)
    semi[0, 1, 2, 5 * 8 + 3] = 10.0  # cell (1, 2), i=5, j=3
    cells, probs = cell_probabilities(semi[0].reshape(-1, 65), None, 0.5, sparse=False)
    ys, xs, scores = candidates(cells, probs, 0.5, 3)
    assert list(zip(ys, xs)) == [(8 + 5, 16 + 3)] and scores[0] > 0.99


def test_border_removal_and_empty_results():
    semi = np.full((1, 4, 4, 65), -10.0, np.float32)
    semi[..., 64] = 10.0  # every cell says "no point" ...
    semi[0, 0, 0, 0] = 20.0  # ... except pixel (0, 0), inside the 4-px border,
    semi[0, 2, 2, 4 * 8 + 4] = 20.0  # and pixel (20, 20)
    desc = np.random.default_rng(0).standard_normal((1, 4, 4, 256)).astype(np.float32)
    det = postprocess({"semi": semi, "desc": desc}, {}, PostprocessConfig())
    np.testing.assert_array_equal(det.keypoints, [[20, 20]])
    det0 = postprocess({"semi": semi, "desc": desc}, {}, PostprocessConfig(border=0))
    assert len(det0.keypoints) == 2
    flat = np.zeros_like(semi)
    flat[..., 64] = 10.0
    none = postprocess({"semi": flat, "desc": desc}, {}, PostprocessConfig())
    assert none.keypoints.shape == (0, 2) and none.descriptors.shape == (0, 256)


def test_dpu_placement_needs_a_model_softmax(real_outputs):
    with pytest.raises(BackendError, match="softmax"):
        postprocess(real_outputs[0], {}, PostprocessConfig(softmax="dpu"))


@pytest.mark.parametrize("kwargs", [{"softmax": "gpu"}, {"threshold": 0.0}, {"threshold": 1.5},
                                    {"nms_radius": -1}, {"max_keypoints": -3}])
def test_bad_config_is_rejected(kwargs):
    with pytest.raises(ConfigError):
        PostprocessConfig(**kwargs)
