"""Streaming: order, overlap, bounded run-ahead, errors from either stage reach the caller, clean shutdown."""

import threading
import time
import tracemalloc

import numpy as np
import pytest
from conftest import TUM

from superpoint_dpu.core.errors import ConfigError
from superpoint_dpu.core.io import read_image
from superpoint_dpu.core.tensors import TensorInfo
from superpoint_dpu.runtime import pipeline as pipeline_module
from superpoint_dpu.runtime.pipeline import SuperPoint
from superpoint_dpu.runtime.streaming import pipelined

H, W = 120, 160


def stream_threads():
    return [t for t in threading.enumerate() if t.name == "superpoint-stream" and t.is_alive()]


class Boom(Exception):
    pass


class FakeInt8Backend:
    """int8 heads that depend on the input (so each frame gives different, reproducible features)."""

    name = "fake-int8"
    fixed_size = (H, W)
    softmax = None

    def __init__(self, fail_at=None):
        self.input = TensorInfo("image", (1, H, W, 1), "int8", 7)
        self.outputs = {
            "semi": TensorInfo("semi", (1, H // 8, W // 8, 65), "int8", 3),
            "desc": TensorInfo("desc", (1, H // 8, W // 8, 256), "int8", 5),
        }
        self.calls = 0
        self.fail_at = fail_at

    def run(self, x):
        self.calls += 1
        if self.fail_at is not None and self.calls == self.fail_at:
            raise Boom(f"backend failed on call {self.calls}")
        rng = np.random.default_rng(int(x.astype(np.int64).sum()))
        semi = rng.integers(-40, 40, (1, H // 8, W // 8, 65)).astype(np.int8)
        semi[..., 64] = 20  # dustbin: a minority of cells reach the threshold
        return {"semi": semi, "desc": rng.integers(-128, 128, (1, H // 8, W // 8, 256)).astype(np.int8)}


@pytest.fixture(scope="module")
def frames():
    from superpoint_dpu.runtime.preprocess import fit_to_size

    return [fit_to_size(read_image(p), H, W)[0] for p in TUM]


def test_results_come_in_order_whatever_the_stage_times():
    rng = np.random.default_rng(0)
    delays = rng.uniform(0, 0.004, (2, 40))

    def produce(k):
        time.sleep(delays[0, k])
        return k * k

    def consume(v):
        time.sleep(delays[1, int(np.sqrt(v))])
        return v

    assert list(pipelined(range(40), produce, consume)) == [k * k for k in range(40)]
    assert not stream_threads()


def test_the_stages_overlap():
    def slow(value):
        time.sleep(0.04)
        return value

    t0 = time.perf_counter()
    assert list(pipelined(range(10), slow, slow)) == list(range(10))
    streamed = time.perf_counter() - t0
    assert streamed < 0.75 * (10 * 2 * 0.04), f"no overlap: {streamed:.3f} s for 10 frames"


@pytest.mark.parametrize("queue_size", [1, 3])
def test_the_backend_runs_at_most_queue_size_plus_two_frames_ahead(queue_size):
    produced = []

    def produce(k):
        produced.append(k)
        return k

    ahead = []

    def consume(k):
        time.sleep(0.005)
        ahead.append(len(produced) - (k + 1))
        return k

    assert list(pipelined(range(60), produce, consume, queue_size=queue_size)) == list(range(60))
    # k+1 results taken, queue_size waiting in the queue, one finished and blocked in put
    assert max(ahead) <= queue_size + 1
    assert max(ahead) >= queue_size  # and it does run ahead


def test_error_in_the_consumer_stops_the_worker_and_reaches_the_caller():
    started = []

    def consume(k):
        if k == 3:
            raise Boom("post-processing failed")
        return k

    got = []
    with pytest.raises(Boom, match="post-processing failed"):
        for k in pipelined(range(1000), lambda k: started.append(k) or k, consume):
            got.append(k)
    assert got == [0, 1, 2]
    assert not stream_threads()
    assert len(started) < 10  # stopped, not run to the end


def _fail_at_5(message):
    def stage(k):
        if k == 5:
            raise Boom(message)
        return k

    return stage


@pytest.mark.parametrize("failing", ["produce", "prepare"])
def test_error_in_a_worker_stage_reaches_the_caller_after_the_earlier_results(failing):
    """An error producing (backend) or preparing (reading, preprocessing) item 5 hands 0-4 over first."""
    stages = {"produce": lambda k: k, "prepare": None}  # the producer case streams without a prepare stage
    stages[failing] = _fail_at_5(f"{failing} failed at 5")
    got = []
    with pytest.raises(Boom, match=f"{failing} failed at 5"):
        for k in pipelined(range(100), stages["produce"], lambda k: k, prepare=stages["prepare"]):
            got.append(k)
    assert got == [0, 1, 2, 3, 4]
    assert not stream_threads()


def test_the_next_item_is_prepared_before_the_current_result_is_handed_over():
    events = []

    def prepare(k):
        events.append(("prepare", k))
        return k

    def consume(k):
        events.append(("consume", k))
        return k

    assert list(pipelined(range(30), lambda k: k, consume, prepare=prepare)) == list(range(30))
    for k in range(29):  # the caller's post-processing never competes with the worker's preprocessing
        assert events.index(("prepare", k + 1)) < events.index(("consume", k))


def test_interruption_in_the_frame_source_reaches_the_caller():
    def frames():
        yield 1
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        list(pipelined(frames(), lambda k: k, lambda k: k))
    assert not stream_threads()


def test_breaking_out_early_shuts_the_worker_down():
    produced = []
    stream = pipelined(range(10_000), lambda k: produced.append(k) or k, lambda k: k, queue_size=2)
    for k in stream:
        if k == 2:
            break
    stream.close()
    assert not stream_threads()
    assert len(produced) <= 2 + 1 + 2 + 1


def test_queue_size_is_checked_at_once():
    with pytest.raises(ConfigError, match="queue_size"):
        pipelined([], lambda k: k, lambda k: k, queue_size=0)


def test_superpoint_stream_equals_detect(frames):
    sp = SuperPoint(FakeInt8Backend(), softmax="ps-sparse")
    serial = [sp.detect(f) for f in frames]
    streamed = list(sp.stream(iter(frames)))
    assert len(streamed) == len(frames)
    for a, b in zip(serial, streamed):
        assert len(a) > 0 and np.array_equal(a.keypoints, b.keypoints) and np.array_equal(a.scores, b.scores)
        assert np.array_equal(a.descriptors, b.descriptors) and b.softmax == "ps-sparse"
        assert b.timings["backend"] >= 0 and b.timings["total"] >= b.timings["backend"]
    assert not stream_threads()


def test_superpoint_stream_error_in_postprocessing(frames, monkeypatch):
    calls = []
    real = pipeline_module.postprocess

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise Boom("injected in the post-processing")
        return real(*args, **kwargs)

    monkeypatch.setattr(pipeline_module, "postprocess", failing)
    backend = FakeInt8Backend()
    got = []
    with pytest.raises(Boom, match="injected"):
        for feats in SuperPoint(backend).stream(frames * 50):
            got.append(feats)
    assert len(got) == 2 and not stream_threads()
    assert backend.calls <= 3 + 2 + 1


def test_superpoint_stream_error_in_the_backend(frames):
    with pytest.raises(Boom, match="call 2"):
        list(SuperPoint(FakeInt8Backend(fail_at=2)).stream(frames))
    assert not stream_threads()


def test_memory_stays_flat_over_a_long_stream(frames):
    sp = SuperPoint(FakeInt8Backend())
    tracemalloc.start()
    try:
        for k, _ in enumerate(sp.stream(frames[i % len(frames)] for i in range(1000))):
            if k == 100:
                warm = tracemalloc.get_traced_memory()[0]
        end = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert end - warm < 1_000_000, f"traced memory grew by {end - warm} bytes over 900 frames"
    assert not stream_threads()
