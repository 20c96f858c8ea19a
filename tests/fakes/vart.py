"""A fake of VART's Python ``vart`` module (not on PyPI), built from the real sources (docs/TOOLCHAIN.md,
"xir and VART on the board" and "Fingerprints and the fingerprint check").

What it mirrors, and from where (Vitis-AI tag v2.5, ``VART`` = ``src/Vitis-AI-Runtime/VART/vart``):

- ``Runner.create_runner(subgraph, mode="")`` keeps the subgraph as a raw pointer and reads it on every run
  (``dpu-runner/src/dpu_kernel.cpp@v2.5``; the binding in ``runner/python/runner_py_module.cpp@v2.5`` adds no
  keep-alive). Here it keeps only a weakref to the subgraph's xir.Graph: a run after Python has freed that Graph
  (no Graph or Subgraph object left) is a use after free, ``FakeAbort``.
- Creating the runner opens the DPU that XRT knows from the .xclbin named in /etc/vart.conf. If that .xclbin is
  not the one built with the programmed bitstream, XRT drives a DPU that is not there: ``FakeAbort`` at the first
  run (on a board: a hang, a crash or garbage). The fake pynq_dpu writes the conf and the files.
- The fingerprint check happens on every job, in ``execute_async``, not at ``create_runner`` /
  ``load_model``, so the first frame aborts: ``LOG_IF(FATAL, XLNX_ENABLE_FINGERPRINT_CHECK && !check_fingerprint)``,
  skipped when the
  model's or the DPU's fingerprint is 0 (``dpu-runner/src/dpu_runner_base_imp.cpp@v2.5`` l. 648-683).
- Tensors are xir.Tensor objects (``name``, ``dims`` NHWC, ``get_attr``, which aborts on a missing key); the
  outputs come in tensor-name order.
- ``execute_async(inputs, outputs, enable_dynamic_array=False)``: lists of buffers; int8 and int16 are XINT
  (an int16 buffer is copied byte for byte, cut to the int8 tensor's size, not converted), float32 is FLOAT,
  any other format is ``CHECK(... "unsupported data type")``, an abort (``runner_py_module.cpp@v2.5``
  l. 163-176). Shape and strides are not checked: a buffer of the wrong size corrupts memory (FakeAbort). With
  float32 inputs the conversion truncates without saturation, ``(int8)(x * 2**fp)``; out of range is undefined
  behaviour in C++, and here it wraps.
- The edge runner is synchronous, releases the GIL, always returns job ``(1, 0)``; ``wait`` returns 0; a second
  ``execute_async`` on a runner still busy aborts with ``CHECK(my_input_.empty())``
  (``dpu-runner/src/imp/dpu_runner_ddr.cpp@v2.5`` l. 172-212).

What the DPU computes, in this order of choice:
``network`` (a callable int8 NHWC input -> {output tensor name: int8 array}, set by a test);
$FAKE_VART_REPLAY, an .npz of recorded runs (``input``, ``semi``, ``desc`` stacked; what board-check's
``--record`` and $FAKE_VART_RECORD write), looked up by the input's bytes, else the nearest recorded input
within REPLAY_TOLERANCE (another OpenCV may resize differently), else an abort; $FAKE_VART_INT8_MODEL, an INT8 QDQ
model run by the emulation backend (needs onnxruntime);
else a deterministic function of the input. $FAKE_VART_PERTURB="TENSOR:INDEX:DELTA" (or ``perturb``) adds DELTA
to one byte of one output of the first run, so tests can check that a bit-exactness report finds it.
"""

import hashlib
import os
import threading
import time
import weakref

import numpy as np
from xir import FakeAbort  # noqa: F401  (FakeAbort is this module's too, as tests use it)

network = None
perturb = None  # (tensor name, flat index, delta)
created = []  # every runner made, for tests
dtypes_seen = []
XINT = (np.int8, np.int16)

# Set by the fake pynq_dpu: where /etc/vart.conf is, and the bitstream the PL was programmed with.
programmed = {"bitstream": None, "xclbin": None, "fingerprint": None, "vart_conf": None}


def input_key(x: np.ndarray) -> str:
    """How a recording names an input [H, W, 1]: the SHA-1 of its int8 bytes."""
    return hashlib.sha1(np.ascontiguousarray(x, np.int8).tobytes()).hexdigest()


ROLES = {65: "semi", 256: "desc"}  # outputs are told apart by channel count


def load_recording(path) -> dict:
    """{input key: {"semi": array, "desc": array}} from an .npz holding ``input``, ``semi``, ``desc`` stacked on
    axis 0 (what board-check and $FAKE_VART_RECORD write)."""
    if not os.path.isfile(path):
        return {}
    with np.load(path) as data:
        return {input_key(x): {"semi": s, "desc": d} for x, s, d in zip(data["input"], data["semi"], data["desc"])}


def _record(path, x, by_role) -> None:
    """Add one run to the recording at ``path`` (rewritten whole, atomically: it is small)."""
    arrays = {"input": [], "semi": [], "desc": []}
    if os.path.isfile(path):
        with np.load(path) as data:
            arrays = {k: list(data[k]) for k in arrays}
    if any(np.array_equal(x[0], seen) for seen in arrays["input"]):
        return
    arrays["input"].append(x[0])
    for role in ("semi", "desc"):
        arrays[role].append(by_role[role][0])
    tmp = f"{path}.{os.getpid()}.tmp.npz"
    np.savez_compressed(tmp, **{k: np.stack(v) for k, v in arrays.items()})
    os.replace(tmp, path)


REPLAY_TOLERANCE = 1.0  # mean |difference| in int8 steps under which a recorded input stands for another


def _replay(path):
    runs = load_recording(path)
    with np.load(path) as data:
        recorded = {input_key(x): x.astype(np.int16) for x in data["input"]}

    def compute(x, outputs):
        key = input_key(x[0])
        if key not in runs:  # another OpenCV may resize a grey level differently: take the nearest input
            same = [(float(np.abs(r - x[0]).mean()), k) for k, r in recorded.items() if r.shape == x[0].shape]
            distance, key = min(same) if same else (np.inf, None)
            if distance > REPLAY_TOLERANCE:
                raise FakeAbort(
                    f"the replayed DPU has no recorded output for this input (nearest: mean difference "
                    f"{distance:.2f} steps) in {path}: record it again on the host (make board-test)"
                )
        return {t.name: runs[key][ROLES[t.dims[-1]]][None] for t in outputs}

    return compute


def _emulated(path):
    from superpoint_dpu.runtime.emulation import EmulationBackend

    emu = EmulationBackend(path)

    def compute(x, outputs):
        out = emu.run(x)
        return {t.name: out[ROLES[t.dims[-1]]] for t in outputs}

    return compute


def _default_network(x, outputs):
    seed = int(np.abs(x.astype(np.int64)).sum()) % (2**32)
    rng = np.random.default_rng(seed)
    return {t.name: rng.integers(-128, 128, size=t.dims, dtype=np.int8) for t in outputs}


_perturbed = []  # the perturbation is applied once per process: one byte of one run


def _perturbation():
    if _perturbed:
        return None
    text = os.environ.get("FAKE_VART_PERTURB")
    if perturb is not None:
        change = perturb
    elif text:
        name, index, delta = text.rsplit(":", 2)
        change = name, int(index), int(delta)
    else:
        return None
    _perturbed.append(change)
    return change


def _configured_xclbin():
    conf = programmed["vart_conf"]
    if conf is None or not os.path.isfile(conf):
        return None
    with open(conf) as f:
        line = f.readline().strip()
    return line.split(" ", 1)[1] if line.startswith("firmware:") and " " in line else None


def _same_file(a, b) -> bool:
    try:
        with open(a, "rb") as fa, open(b, "rb") as fb:
            return fa.read() == fb.read()
    except OSError:
        return False


class Runner:
    def __init__(self, subgraph):
        self._graph = weakref.ref(subgraph.get_graph())  # a raw pointer into the Graph: it is not kept alive
        self._node = subgraph.node
        self._inputs = subgraph.get_input_tensors()
        self._outputs = sorted(subgraph.get_output_tensors(), key=lambda t: t.name)
        self._busy = threading.Lock()
        self._compute = None
        self.calls = 0
        self.waited = []

    @staticmethod
    def create_runner(subgraph, mode: str = "") -> "Runner":
        if mode not in ("", "run"):
            raise RuntimeError(f"unknown runner mode {mode}")
        if not subgraph.has_attr("device") or subgraph.get_attr("device").upper() != "DPU":
            raise RuntimeError(f"subgraph {subgraph.get_name()} is not a DPU subgraph")
        if programmed["bitstream"] is None:
            raise FakeAbort("no DPU overlay is loaded: xrt cannot find a DPU (process aborts)")
        runner = Runner(subgraph)
        created.append(runner)
        return runner

    def get_input_tensors(self):
        return list(self._inputs)

    def get_output_tensors(self):
        return list(self._outputs)

    @staticmethod
    def _check(buffers, tensors, what):
        if not isinstance(buffers, (list, tuple)) or len(buffers) != len(tensors):
            raise FakeAbort(f"{what}: expected a list of {len(tensors)} arrays (process aborts)")
        for buf, t in zip(buffers, tensors):
            dtypes_seen.append(str(buf.dtype))
            if buf.dtype not in XINT + (np.float32,):
                raise FakeAbort(f"{what} {t.name}: unsupported data type {buf.dtype} (CHECK fails, process aborts)")
            if buf.size != t.get_data_size() or not buf.flags["C_CONTIGUOUS"]:
                raise FakeAbort(f"{what} {t.name}: buffer of {buf.size} elements for {t.dims} (memory corrupted)")

    def _check_hardware(self):
        xclbin = _configured_xclbin()
        if xclbin is None or not _same_file(xclbin, programmed["xclbin"]):
            raise FakeAbort(
                f"/etc/vart.conf names {xclbin}, which is not the .xclbin of the programmed bitstream "
                f"{programmed['bitstream']}: XRT drives a DPU that is not there (hang or crash)"
            )
        model = self._node.attrs.get("dpu_fingerprint", 0)
        dpu = programmed["fingerprint"] or 0
        enabled = os.environ.get("XLNX_ENABLE_FINGERPRINT_CHECK", "1") != "0"
        if enabled and model and dpu and model != dpu:
            raise FakeAbort(
                f"CHECK fingerprint fail ! model_fingerprint 0x{model:x} dpu_fingerprint 0x{dpu:x}; "
                "fingerprint check failure. (process aborts)"
            )

    def _network(self):
        if network is not None:
            return lambda x, outputs: network(x)
        if self._compute is None:
            if os.environ.get("FAKE_VART_REPLAY"):
                self._compute = _replay(os.environ["FAKE_VART_REPLAY"])
            elif os.environ.get("FAKE_VART_INT8_MODEL"):
                self._compute = _emulated(os.environ["FAKE_VART_INT8_MODEL"])
            else:
                self._compute = _default_network
        return self._compute

    def execute_async(self, inputs, outputs, enable_dynamic_array: bool = False):
        self._check(inputs, self._inputs, "input")
        self._check(outputs, self._outputs, "output")
        if not self._busy.acquire(blocking=False):
            raise FakeAbort("Check failed: my_input_.empty(): two execute_async calls on one runner (process aborts)")
        try:
            if self._graph() is None:  # the kernel reads its subgraph on every run
                raise FakeAbort(
                    f"the runner of subgraph {self._node.name} runs after its xir.Graph was freed: keep "
                    "the Graph alive as long as its runners (use after free: crash or garbage)"
                )
            self._check_hardware()
            time.sleep(0.001)  # the DPU works; the GIL is released
            x = inputs[0]
            if x.dtype == np.float32:  # truncation; out of range is undefined in C++, here it wraps
                fp = self._inputs[0].get_attr("fix_point")
                x = (x * 2.0**fp).astype(np.int64).astype(np.int8)
            elif x.dtype == np.int16:  # raw bytes, cut to the int8 tensor's size
                x = np.frombuffer(x.tobytes(), np.int8)[: x.size]
            x = np.ascontiguousarray(x.reshape(self._inputs[0].dims).astype(np.int8))
            result = self._network()(x, self._outputs)
            if os.environ.get("FAKE_VART_RECORD"):
                _record(
                    os.environ["FAKE_VART_RECORD"],
                    x,
                    {ROLES[t.dims[-1]]: np.asarray(result[t.name], np.int8) for t in self._outputs},
                )
            change = _perturbation()
            for buf, t in zip(outputs, self._outputs):
                q = np.array(result[t.name], np.int8).reshape(t.dims)
                if change is not None and change[0] == t.name:
                    flat = q.reshape(-1)
                    flat[change[1]] = np.int8((int(flat[change[1]]) + change[2] + 128) % 256 - 128)
                target = buf.reshape(-1)
                if buf.dtype == np.float32:
                    target[:] = (q.astype(np.float32) * np.float32(2.0 ** -t.get_attr("fix_point"))).reshape(-1)
                elif buf.dtype == np.int16:
                    target.view(np.int8)[: q.size] = q.reshape(-1)
                else:
                    target[:] = q.reshape(-1)
            self.calls += 1
        finally:
            self._busy.release()
        return 1, 0

    def wait(self, job):
        if not isinstance(job, (tuple, list)) or len(job) != 2:
            raise TypeError(
                "wait(): incompatible function arguments; it takes the (job_id, status) pair that "
                "execute_async returned"
            )
        self.waited.append(job[0])
        return 0
