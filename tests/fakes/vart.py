"""A fake of VART's Python ``vart`` module (not on PyPI) that behaves as docs/VITIS_AI_NOTES.md describes.

- ``Runner.create_runner(subgraph, "run")`` on a DPU subgraph; a fingerprint that differs from the loaded overlay's
  "aborts the process" (here: raises ``FakeAbort``, a BaseException no ``except Exception`` catches).
- Tensors have ``name``, ``dims`` (NHWC) and ``get_attr("fix_point")``; outputs come in tensor-name order.
- ``execute_async(inputs, outputs)`` takes lists of numpy arrays; dtype int8 or float32, anything else aborts; shape
  and strides are not checked, but a buffer of the wrong size or layout "corrupts memory" (FakeAbort). With float32
  inputs the conversion truncates and wraps: ``(int8)(x * 2**fp)``. It is synchronous and returns
  ``(job_id, status)``; ``wait`` takes that tuple.
- What the DPU computes is ``network``: a callable int8 NHWC input -> {output tensor name: int8 array}, set by the
  test; else, with $FAKE_VART_INT8_MODEL naming an INT8 QDQ model, that model in the emulation backend (outputs
  matched by channel count; for notebooks run on the fake board); else a deterministic function of the input.
"""
import itertools
import os

import numpy as np


class FakeAbort(BaseException):
    """What would kill the Python process on a board."""


network = None
overlay_fingerprint = None  # set by pynq_dpu.DpuOverlay; None: no overlay programmed
created = []  # every runner made, for tests
dtypes_seen = []


class Tensor:
    def __init__(self, xtensor):
        self.name = xtensor.name
        self.dims = list(xtensor.shape)
        self._fix_point = xtensor.fix_point
        self.dtype = "xint8"

    def get_attr(self, key: str):
        if key != "fix_point" or self._fix_point is None:
            raise RuntimeError(f"tensor {self.name} has no attribute {key}")
        return self._fix_point


def _emulated(path, outputs):
    from superpoint_dpu.runtime.emulation import EmulationBackend

    emu = EmulationBackend(path)
    role = {65: "semi", 256: "desc"}

    def compute(x):
        out = emu.run(x)
        return {t.name: out[role[t.dims[-1]]] for t in outputs}

    return compute


def _default_network(x, outputs):
    seed = int(np.abs(x.astype(np.int64)).sum()) % (2 ** 32)
    rng = np.random.default_rng(seed)
    return {t.name: rng.integers(-128, 128, size=t.dims, dtype=np.int8) for t in outputs}


class Runner:
    _jobs = itertools.count(1)

    def __init__(self, subgraph):
        self.subgraph = subgraph
        self.inputs = [Tensor(t) for t in subgraph.node.inputs]
        self.outputs = sorted((Tensor(t) for t in subgraph.node.outputs), key=lambda t: t.name)
        self.calls = 0
        self.waited = []

    @staticmethod
    def create_runner(subgraph, mode: str = "run") -> "Runner":
        if mode != "run":
            raise RuntimeError(f"unknown runner mode {mode}")
        if subgraph.get_attr("device").upper() != "DPU":
            raise RuntimeError(f"subgraph {subgraph.get_name()} is not a DPU subgraph")
        if overlay_fingerprint is None:
            raise FakeAbort("no DPU overlay is loaded: xrt cannot find a DPU (process aborts)")
        fingerprint = subgraph.get_attr("dpu_fingerprint")
        if fingerprint != overlay_fingerprint:
            raise FakeAbort(f"CHECK fingerprint fail: 0x{fingerprint:x} vs 0x{overlay_fingerprint:x} (process aborts)")
        runner = Runner(subgraph)
        created.append(runner)
        return runner

    def get_input_tensors(self):
        return list(self.inputs)

    def get_output_tensors(self):
        return list(self.outputs)

    @staticmethod
    def _check(buffers, tensors, what):
        if not isinstance(buffers, list) or len(buffers) != len(tensors):
            raise FakeAbort(f"{what}: expected a list of {len(tensors)} arrays (process aborts)")
        for buf, t in zip(buffers, tensors):
            dtypes_seen.append(str(buf.dtype))
            if buf.dtype not in (np.int8, np.float32):
                raise FakeAbort(f"{what} {t.name}: unsupported dtype {buf.dtype} (process aborts)")
            if buf.size != int(np.prod(t.dims)) or not buf.flags["C_CONTIGUOUS"]:
                raise FakeAbort(f"{what} {t.name}: buffer of {buf.size} elements for {t.dims} (memory corrupted)")

    def execute_async(self, inputs, outputs):
        self._check(inputs, self.inputs, "input")
        self._check(outputs, self.outputs, "output")
        x = inputs[0]
        if x.dtype == np.float32:
            fp = self.inputs[0].get_attr("fix_point")
            x = (x * 2.0 ** fp).astype(np.int64).astype(np.int8)  # truncation, then wrap-around
        x = x.reshape(self.inputs[0].dims)
        if network is None and os.environ.get("FAKE_VART_INT8_MODEL") and not hasattr(self, "_emulation"):
            self._emulation = _emulated(os.environ["FAKE_VART_INT8_MODEL"], self.outputs)
        compute = network or getattr(self, "_emulation", None) or (lambda a: _default_network(a, self.outputs))
        result = compute(x)
        for buf, t in zip(outputs, self.outputs):
            q = np.asarray(result[t.name], np.int8).reshape(t.dims)
            flat = buf.reshape(-1)
            if buf.dtype == np.float32:
                flat[:] = (q.astype(np.float32) * np.float32(2.0 ** -t.get_attr("fix_point"))).reshape(-1)
            else:
                flat[:] = q.reshape(-1)
        self.calls += 1
        return next(self._jobs), 0

    def wait(self, job):
        if not isinstance(job, tuple) or len(job) != 2:
            raise TypeError("wait() takes the (job_id, status) tuple returned by execute_async")
        self.waited.append(job[0])
        return 0
