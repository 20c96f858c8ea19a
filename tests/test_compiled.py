"""The compiled post-processing (runtime/compiled.py, runtime/kernels.py) gives the numpy path's keypoints and
scores bit for bit, and its descriptors to float32 rounding; without numba the numpy path runs."""

import sys

import numpy as np
import pytest
from conftest import quantized, requires
from hypothesis import given, settings
from hypothesis import strategies as st

from superpoint_dpu.core.contract import PostprocessConfig
from superpoint_dpu.core.errors import BackendError
from superpoint_dpu.core.fixed_point import SOFTMAX_FIX_POINT, ModelSoftmax
from superpoint_dpu.runtime import compiled
from superpoint_dpu.runtime.postprocess import postprocess

needs_numba = requires("numba")


def _both(outputs, fix_points, config, model_softmax=None):
    fast = postprocess(outputs, fix_points, config, model_softmax=model_softmax, compiled=True)
    plain = postprocess(outputs, fix_points, config, model_softmax=model_softmax, compiled=False)
    return fast, plain


def _assert_same(fast, plain):
    np.testing.assert_array_equal(fast.keypoints, plain.keypoints)
    np.testing.assert_array_equal(fast.scores, plain.scores)
    assert fast.scores.dtype == plain.scores.dtype == np.float32
    assert fast.keypoints.dtype == plain.keypoints.dtype == np.float32
    np.testing.assert_allclose(fast.descriptors, plain.descriptors, atol=1e-6)
    assert fast.cells_evaluated == plain.cells_evaluated


@needs_numba
@pytest.mark.parametrize("softmax", ["ps", "ps-sparse"])
@pytest.mark.parametrize("max_keypoints", [1000, 37, 0, None])
def test_compiled_equals_numpy_on_real_heads(real_outputs, softmax, max_keypoints):
    config = PostprocessConfig(softmax=softmax, max_keypoints=max_keypoints)
    for out in real_outputs:
        fast, plain = _both(out, {}, config)
        assert (len(plain.keypoints) == 0) == (max_keypoints == 0)
        _assert_same(fast, plain)
        q = {"semi": quantized(out["semi"], 3), "desc": quantized(out["desc"], 7)}  # the DPU's int8 heads
        _assert_same(*_both(q, {"semi": 3, "desc": 7}, config))


@needs_numba
def test_compiled_equals_numpy_for_the_models_own_softmax(real_outputs):
    recipe = ModelSoftmax(3, SOFTMAX_FIX_POINT, "DPU_ROUND", "the model-zoo recipe")
    for out in real_outputs:
        q = {"semi": quantized(out["semi"], 3), "desc": quantized(out["desc"], 7)}
        fast, plain = _both(q, {"semi": 3, "desc": 7}, PostprocessConfig(softmax="ps-int8"), recipe)
        assert len(np.unique(plain.scores)) < len(plain.scores) / 3  # 1/128 steps: many ties, in pixel order
        _assert_same(fast, plain)


@needs_numba
@settings(max_examples=40, deadline=None)
@given(
    st.integers(1, 9),
    st.integers(1, 11),
    st.integers(0, 2**31 - 1),
    st.sampled_from([None, 0, 2, 5]),
    st.integers(0, 5),
    st.integers(0, 6),
    st.sampled_from([0.001, 0.015, 0.2]),
    st.sampled_from(["ps", "ps-sparse"]),
)
def test_compiled_equals_numpy_on_random_heads(hc, wc, seed, fix_point, radius, border, threshold, softmax):
    # Peaky random logits, int8 ones with many ties, and a scale that needs the max shift (fix point 0: +-128).
    rng = np.random.default_rng(seed)
    semi = (rng.standard_normal((1, hc, wc, 65)) * rng.choice([1.0, 6.0, 40.0])).astype(np.float32)
    desc = rng.standard_normal((1, hc, wc, 16)).astype(np.float32)
    fix_points = {}
    if fix_point is not None:
        semi, fix_points = quantized(semi / 2.0**fix_point, fix_point), {"semi": fix_point}
    config = PostprocessConfig(softmax, threshold, radius, border, max_keypoints=int(rng.integers(0, 40)))
    _assert_same(*_both({"semi": semi, "desc": desc}, fix_points, config))


@needs_numba
def test_the_switch(monkeypatch, real_outputs):
    assert compiled.kernels() is not None
    monkeypatch.setenv("SUPERPOINT_DPU_JIT", "0")
    assert compiled.kernels() is None
    with pytest.raises(BackendError, match="SUPERPOINT_DPU_JIT=0"):
        postprocess(real_outputs[0], {}, PostprocessConfig(), compiled=True)
    assert len(postprocess(real_outputs[0], {}, PostprocessConfig()).keypoints) > 50


def test_without_numba_the_numpy_path_runs(monkeypatch, real_outputs):
    monkeypatch.setattr(compiled, "_LOADED", {})
    monkeypatch.setitem(sys.modules, "numba", None)  # import numba -> ImportError, as where it is not installed
    monkeypatch.delitem(sys.modules, "superpoint_dpu.runtime.kernels", raising=False)
    monkeypatch.delattr(sys.modules["superpoint_dpu.runtime"], "kernels", raising=False)
    assert compiled.kernels() is None
    with pytest.raises(BackendError, match="needs numba"):
        postprocess(real_outputs[0], {}, PostprocessConfig(), compiled=True)
    det = postprocess(real_outputs[0], {}, PostprocessConfig())
    assert len(det.keypoints) > 50 and det.descriptors.shape == (len(det.keypoints), 256)
