"""The whole post-processing (runtime/postprocess.py) equals the plain reference algorithm, on real network outputs."""

import numpy as np
import pytest

from superpoint_dpu.core.contract import PostprocessConfig
from superpoint_dpu.core.errors import BackendError, ConfigError
from superpoint_dpu.runtime.postprocess import candidates, postprocess
from superpoint_dpu.runtime.reference import (
    reference_postprocess,
)
from superpoint_dpu.runtime.softmax import cell_probabilities


@pytest.mark.parametrize("compiled", [False, None])  # the numpy path, and the kernels where numba is installed
@pytest.mark.parametrize("max_keypoints", [1000, 50, None])
def test_whole_postprocess_equals_reference(real_outputs, max_keypoints, compiled):
    for out in real_outputs:
        ref_kp, ref_scores, ref_desc = reference_postprocess(
            out["semi"][0], out["desc"][0], max_keypoints=max_keypoints
        )
        for mode in ("ps", "ps-sparse"):
            det = postprocess(out, {}, PostprocessConfig(softmax=mode, max_keypoints=max_keypoints), compiled=compiled)
            np.testing.assert_array_equal(det.keypoints, ref_kp)
            np.testing.assert_allclose(det.scores, ref_scores, rtol=2e-6)
            np.testing.assert_allclose(det.descriptors, ref_desc, atol=2e-6)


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


def test_ps_int8_placement_needs_a_model_softmax_and_auto_is_per_stream(real_outputs):
    for name in ("ps-int8", "dpu"):  # dpu: the old name, still accepted
        with pytest.raises(BackendError, match="has none"):
            postprocess(real_outputs[0], {}, PostprocessConfig(softmax=name))
    assert PostprocessConfig(softmax="dpu").softmax == "ps-int8"
    with pytest.raises(ConfigError, match="per stream"):
        postprocess(real_outputs[0], {}, PostprocessConfig(softmax="auto"))


@pytest.mark.parametrize(
    "kwargs", [{"softmax": "gpu"}, {"threshold": 0.0}, {"threshold": 1.5}, {"nms_radius": -1}, {"max_keypoints": -3}]
)
def test_bad_config_is_rejected(kwargs):
    with pytest.raises(ConfigError):
        PostprocessConfig(**kwargs)
