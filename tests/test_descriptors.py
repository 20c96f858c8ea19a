"""Bilinear descriptor sampling (runtime/descriptors.py) equals the per-point reference."""

import numpy as np
from conftest import quantized

from superpoint_dpu.runtime.descriptors import sample_descriptors
from superpoint_dpu.runtime.reference import (
    reference_sample,
)


def test_sampling_matches_per_point_reference(real_outputs):
    rng = np.random.default_rng(0)
    desc = real_outputs[0]["desc"][0]
    h, w = desc.shape[0] * 8, desc.shape[1] * 8
    # Integer pixels as the detector gives, sub-pixel ones, and points on and past the map edges.
    xy = np.concatenate(
        [
            rng.integers(0, [w, h], (200, 2)),
            rng.random((200, 2)) * [w, h],
            [[0, 0], [w - 1, h - 1], [3.5, 3.5], [w - 4.5, 0], [-2, h + 3]],
        ]
    ).astype(np.float32)
    fast = sample_descriptors(desc, xy)
    slow = reference_sample(np.transpose(desc, (2, 0, 1)), xy)
    np.testing.assert_allclose(fast, slow, atol=2e-6)
    np.testing.assert_allclose(np.linalg.norm(fast, axis=1), 1.0, atol=1e-5)
    # int8 maps (the DPU's) give the same directions as their float values
    q = quantized(desc, 3)
    np.testing.assert_allclose(sample_descriptors(q, xy), sample_descriptors(q.astype(np.float32) / 8, xy), atol=1e-6)
