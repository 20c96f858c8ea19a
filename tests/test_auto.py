"""Placement ``auto`` (runtime/auto.py): probe the first frames, then the fastest placement that keeps ps's matches.

numpy and OpenCV only: the backends replay the golden heads (tests/data/golden_heads.npz)."""

import numpy as np
import pytest
from conftest import GoldenInt8Backend

from superpoint_dpu.core.contract import PLACEMENTS
from superpoint_dpu.core.errors import ConfigError
from superpoint_dpu.runtime.auto import PROBE_FRAMES, _Sample, decide
from superpoint_dpu.runtime.backends import Backend
from superpoint_dpu.runtime.paced import PacedBackend
from superpoint_dpu.runtime.pipeline import SuperPoint

# The paper's Table III at 416x128 (docs: EVALUATION.md): DPU inference 16.86 ms, the PS softmax 3.80 ms.
PAPER_INFERENCE_S = 16.86e-3


def _frames(sizes, count):
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, size, dtype=np.uint8) for size in sizes for _ in range(count)]


def test_golden_backend_follows_the_protocol(real_outputs):
    assert isinstance(GoldenInt8Backend(real_outputs), Backend)
    with pytest.raises(ConfigError, match="lacks"):
        SuperPoint(object())


def test_at_the_papers_stage_times_the_ps_work_hides_and_auto_takes_ps_sparse(real_outputs):
    backend = PacedBackend(GoldenInt8Backend(real_outputs[:2]), PAPER_INFERENCE_S)
    sp = SuperPoint(backend, softmax="auto")
    frames = _frames([(240, 320)], 2 * PROBE_FRAMES)
    results = list(sp.stream(frames))
    assert [f.softmax for f in results[: PROBE_FRAMES - 1]] == ["ps"] * (PROBE_FRAMES - 1)  # probing reports ps
    assert {f.softmax for f in results[PROBE_FRAMES:]} == {"ps-sparse"}
    assert "chose ps-sparse" in sp.notes[-1] and "hides behind the backend" in sp.notes[-1]
    exact = SuperPoint(backend, softmax="ps")
    for frame, feats in zip(frames, results):
        np.testing.assert_array_equal(feats.keypoints, exact.detect(frame).keypoints)


def test_a_new_image_size_is_probed_again(real_outputs):
    backend = PacedBackend(GoldenInt8Backend(real_outputs), PAPER_INFERENCE_S)
    sp = SuperPoint(backend, softmax="auto")
    results = [sp.detect(frame) for frame in _frames([(240, 320), (200, 296)], PROBE_FRAMES + 1)]
    assert results[PROBE_FRAMES].softmax == "ps-sparse"
    assert results[PROBE_FRAMES + 1].softmax == "ps"  # the first frame at 200x296: probing again
    assert "200x296" in sp.notes[-1] and "chose ps-sparse" in sp.notes[-1]


def test_when_the_ps_is_the_bottleneck_auto_takes_the_fastest_placement_that_keeps_the_matches(
    real_outputs, monkeypatch
):
    monkeypatch.setenv("SUPERPOINT_DPU_JIT", "0")  # the numpy path: the compiled one hides behind preprocessing
    backend = PacedBackend(GoldenInt8Backend(real_outputs[:2]), 1e-5)
    sp = SuperPoint(backend, softmax="auto", threshold=5e-4, max_keypoints=None)  # ~500 points: a heavy PS stage
    sp.auto.probe_frames = 15  # medians robust to a loaded machine
    results = [sp.detect(frame) for frame in _frames([(240, 320)], 20)]  # serial: stage times without GIL waits
    chosen = results[-1].softmax
    assert chosen in PLACEMENTS and "hides behind the backend" not in sp.notes[-1]
    assert f"chose {chosen}" in sp.notes[-1]


def _samples(backend_ms, post_ms, int8_keeps_matches: bool):
    rng = np.random.default_rng(1)
    samples = []
    for _ in range(PROBE_FRAMES):
        d = rng.normal(size=(200, 256)).astype(np.float32)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        noise = d if int8_keeps_matches else rng.normal(size=d.shape).astype(np.float32)
        samples.append(
            _Sample(
                backend_ms / 1e3, {p: t / 1e3 for p, t in post_ms.items()}, {"ps": d, "ps-sparse": d, "ps-int8": noise}
            )
        )
    return samples


@pytest.mark.parametrize(
    "backend_ms, post_ms, keeps, expected, why",
    [
        (16.86, {"ps": 3.8, "ps-sparse": 2.0, "ps-int8": 1.5}, False, "ps-sparse", "hides behind the backend"),
        (1.0, {"ps": 10.0, "ps-sparse": 8.0, "ps-int8": 4.0}, True, "ps-int8", "keeps 100.0 % of ps's matches"),
        (1.0, {"ps": 10.0, "ps-sparse": 8.0, "ps-int8": 4.0}, False, "ps-sparse", "exact"),
        (1.0, {"ps": 10.0, "ps-sparse": 4.05, "ps-int8": 4.0}, True, "ps-sparse", "within 2 % of the fastest"),
    ],
)
def test_the_decision_rule(backend_ms, post_ms, keeps, expected, why):
    placement, reason = decide(_samples(backend_ms, post_ms, keeps), tuple(post_ms), 0.02, (240, 320))
    assert placement == expected and why in reason, reason
