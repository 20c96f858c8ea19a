"""INT8 emulation backend: a QDQ ONNX model in onnxruntime, behind exactly the DPU's contract.

Input: one int8 NHWC [1, H, W, 1] tensor with its fix point (the runtime quantises the image
itself, half up, saturated). Outputs: int8 NHWC ``semi`` [1, H/8, W/8, 65] and ``desc``
[1, H/8, W/8, 256] with their fix points, told apart by channel count. Its ``softmax`` is the model-zoo CPU
subgraph fix2float -> softmax -> float2fix (fix point 7) that a compiled xmodel carries, for placement ps-int8.

Inside, by default (``arithmetic="integer"``), onnxruntime computes on the int8 codes: the QDQ model is rewritten
into integer convolutions with int32 accumulators and the DPU's requantisation (runtime/integer_graph.py).
``arithmetic="float"`` keeps the former path for one release, for comparison: float convolutions on values of the
int8 grid, each activation quantiser rewritten to round ties up (``with_dpu_rounding``); it is exact only while the
accumulators stay below 2**24. docs/EMULATION.md lists what remains different from the DPU.
"""

import math
from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np

from ..core.contract import DESC_CHANNELS, SEMI_CHANNELS
from ..core.errors import BackendError, ModelError, require
from ..core.fixed_point import SOFTMAX_FIX_POINT, ModelSoftmax, fix2float
from ..core.tensors import TensorInfo, nchw_to_nhwc
from .backends import check_input


def fix_point_of(scale: float, what: str) -> int:
    """fp with scale == 2**-fp exactly; ModelError if the scale is not a power of two."""
    fp = -math.log2(scale) if scale > 0 else float("nan")
    if not math.isfinite(fp) or fp != round(fp) or 2.0 ** -round(fp) != scale:
        raise ModelError(
            f"{what}: scale {scale!r} is not a power of two; the DPU needs 2**-fix_point scales "
            f"(quantise with the XINT8 configuration)"
        )
    return int(round(fp))


def qdq_io_fix_points(model) -> Tuple[int, Dict[str, int]]:
    """(input fix point, {output name: fix point}) from a QDQ model's first Q and last DQ nodes."""
    from onnx import numpy_helper

    graph = model.graph
    inits = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    consts = {
        n.output[0]: numpy_helper.to_array(n.attribute[0].t)
        for n in graph.node
        if n.op_type == "Constant" and n.attribute
    }
    values = {**inits, **consts}

    def scale_and_zero(node) -> Tuple[float, int]:
        scale = values.get(node.input[1])
        zero = values.get(node.input[2]) if len(node.input) > 2 else np.zeros(())
        if scale is None or np.size(scale) != 1:
            raise ModelError(f"{node.name}: needs one per-tensor scale (the DPU has no per-channel scales)")
        if zero is not None and np.any(zero != 0):
            raise ModelError(f"{node.name}: zero point {zero} is not 0; the DPU's int8 is symmetric")
        return float(np.asarray(scale).reshape(())), 0

    input_name = graph.input[0].name
    quant_types = ("QuantizeLinear",)
    first = [n for n in graph.node if n.op_type in quant_types and n.input[0] == input_name]
    if not first:
        raise ModelError(
            "the model's input is not quantised (no QuantizeLinear on it): this is not an INT8 "
            "QDQ model; create one with `superpoint-dpu quantize`"
        )
    fp_in = fix_point_of(scale_and_zero(first[0])[0], f"input {input_name}")
    outputs = {}
    producers = {o: n for n in graph.node for o in n.output}
    for out in graph.output:
        node = producers.get(out.name)
        if node is None or node.op_type != "DequantizeLinear":
            raise ModelError(f"output {out.name} does not come from a DequantizeLinear: not an INT8 QDQ model")
        outputs[out.name] = fix_point_of(scale_and_zero(node)[0], f"output {out.name}")
    return fp_in, outputs


def with_dpu_rounding(model):
    """A copy of a QDQ model whose activation QuantizeLinear -> DequantizeLinear pairs round ties up.

    onnxruntime's QuantizeLinear rounds ties to even; the DPU computes floor(x * 2**fp + 0.5)
    and saturates. Each pair becomes Mul(2**fp) -> Add(0.5) -> Floor -> Clip(-128, 127) ->
    Mul(2**-fp), which is exact in float32 for every value the int8 grid can hold.
    """
    import onnx
    from onnx import helper, numpy_helper

    m = onnx.ModelProto()
    m.CopyFrom(model)
    graph = m.graph
    values = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    consumers = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    new_nodes, dropped, rename = [], set(), {}  # dropped: outputs of the replaced DequantizeLinear nodes
    consts = []

    def const(name, value):
        consts.append(numpy_helper.from_array(np.array(value, np.float32), name))
        return name

    for node in graph.node:
        if node.op_type != "QuantizeLinear" or node.input[0] in values:
            continue
        users = consumers.get(node.output[0], [])
        if not users or any(u.op_type != "DequantizeLinear" for u in users):
            continue
        fp = fix_point_of(float(values[node.input[1]].reshape(())), node.name)
        base = node.output[0] + "_dpu"
        out = base + "_out"
        chain = [
            helper.make_node("Mul", [node.input[0], const(base + "_up", 2.0**fp)], [base + "_scaled"]),
            helper.make_node("Add", [base + "_scaled", const(base + "_half", 0.5)], [base + "_shifted"]),
            helper.make_node("Floor", [base + "_shifted"], [base + "_floor"]),
            helper.make_node(
                "Clip", [base + "_floor", const(base + "_lo", -128.0), const(base + "_hi", 127.0)], [base + "_codes"]
            ),
            helper.make_node("Mul", [base + "_codes", const(base + "_down", 2.0**-fp)], [out]),
        ]
        new_nodes.append((node, chain))
        for u in users:
            dropped.add(u.output[0])
            rename[u.output[0]] = out
    rebuilt = []
    chains = {n.output[0]: c for n, c in new_nodes}  # nodes keyed by output: names may be empty
    for node in graph.node:
        if node.output[0] in chains:
            rebuilt.extend(chains[node.output[0]])
        elif node.output[0] not in dropped:
            for i, name in enumerate(node.input):
                node.input[i] = rename.get(name, name)
            rebuilt.append(node)
    for out in graph.output:
        if out.name in rename:  # keep the graph output's name: end the chain in an Identity
            rebuilt.append(helper.make_node("Identity", [rename[out.name]], [out.name]))
    del graph.node[:]
    graph.node.extend(rebuilt)
    graph.initializer.extend(consts)
    return m


ARITHMETICS = ("integer", "float")


class EmulationBackend:
    """The INT8 QDQ model in onnxruntime with the DPU's int8 NHWC input/output contract.

    ``arithmetic="integer"`` (default): integer convolutions, exact (``integer_graph``). ``arithmetic="float"``:
    float convolutions on the int8 grid; there ``rounding="dpu"`` (default) rewrites every activation quantiser to
    round ties up as the DPU does and ``rounding="onnxruntime"`` keeps QuantizeLinear's ties-to-even.
    ``threads``: onnxruntime's intra-op threads (default: every core this process may use).
    """

    name = "int8"

    def __init__(self, model, threads: Optional[int] = None, rounding: str = "dpu", arithmetic: str = "integer"):
        onnx = require("onnx", "host")
        from .backends import default_threads, describe_onnx_model, onnx_session

        if rounding not in ("dpu", "onnxruntime"):
            raise BackendError(f"rounding must be 'dpu' or 'onnxruntime', got {rounding!r}")
        if arithmetic not in ARITHMETICS:
            raise BackendError(f"arithmetic must be one of {ARITHMETICS}, got {arithmetic!r}")
        if arithmetic == "integer" and rounding != "dpu":
            raise BackendError("rounding='onnxruntime' exists only in the float emulation: pass arithmetic='float'")
        self.threads = threads or default_threads()
        self.model_path = Path(model)
        session = onnx_session(self.model_path, self.threads)
        (height, width), roles = describe_onnx_model(session, self.model_path)
        try:
            proto = onnx.load(str(self.model_path), load_external_data=False)
        except Exception as exc:
            raise ModelError(f"{self.model_path}: cannot read the ONNX graph ({exc})") from exc
        fp_in, fp_out = qdq_io_fix_points(proto)
        self.arithmetic, self.rounding, self.layers = arithmetic, rounding, []
        self._zero: Dict[str, int] = {}
        if arithmetic == "integer":
            from .integer_graph import integer_graph

            graph = integer_graph(proto)
            session = _session_from_proto(graph.model, self.threads)
            self.layers, self._zero = graph.layers, graph.output_zero
        elif rounding == "dpu":
            session = _session_from_proto(with_dpu_rounding(proto), self.threads)
        self._session, self._roles = session, roles
        self._input_name = session.get_inputs()[0].name
        self.fixed_size = (height, width)
        self.input = TensorInfo(self._input_name, (1, height, width, 1), "int8", fp_in)
        hc, wc = height // 8, width // 8
        self.outputs = {
            "semi": TensorInfo(roles["semi"], (1, hc, wc, SEMI_CHANNELS), "int8", fp_out[roles["semi"]]),
            "desc": TensorInfo(roles["desc"], (1, hc, wc, DESC_CHANNELS), "int8", fp_out[roles["desc"]]),
        }
        self.softmax = ModelSoftmax(
            self.outputs["semi"].fix_point,
            SOFTMAX_FIX_POINT,
            "DPU_ROUND",
            f"the model-zoo recipe fix2float -> softmax -> float2fix (fix point {SOFTMAX_FIX_POINT}), on the PS",
        )

    def run(self, x: np.ndarray) -> Dict[str, np.ndarray]:
        check_input(x, self.input, self.fixed_size)
        names = [self._roles["semi"], self._roles["desc"]]
        if self.arithmetic == "integer":
            codes = (x.view(np.uint8) ^ np.uint8(128)).reshape(1, 1, x.shape[1], x.shape[2])  # code + 128
            semi, desc = self._session.run(names, {self._input_name: codes})
            return {
                role: _codes(out, self._zero[name]) for role, name, out in zip(("semi", "desc"), names, (semi, desc))
            }
        real = fix2float(x, self.input.fix_point).reshape(1, 1, x.shape[1], x.shape[2])
        semi, desc = self._session.run(names, {self._input_name: real})
        out = {
            "semi": to_int8(nchw_to_nhwc(semi), self.outputs["semi"]),
            "desc": to_int8(nchw_to_nhwc(desc), self.outputs["desc"]),
        }
        return out


def _codes(out: np.ndarray, zero: int) -> np.ndarray:
    """int8 NHWC codes of an integer-graph output (uint8 NCHW holding code + zero)."""
    nhwc = nchw_to_nhwc(out)
    return (nhwc ^ np.uint8(128)).view(np.int8) if zero == 128 else nhwc.view(np.int8)


def _session_from_proto(model, threads: Optional[int]):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3  # errors only: QDQ models make it list every folded initializer
    if threads:
        options.intra_op_num_threads = threads
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])


def to_int8(values: np.ndarray, info: TensorInfo) -> np.ndarray:
    """Exact int8 codes of dequantised values that lie on the 2**-fp grid (BackendError if not)."""
    q = values.astype(np.float64) * 2.0**info.fix_point
    codes = np.rint(q)
    if np.abs(q - codes).max(initial=0.0) > 1e-3 or codes.min(initial=0) < -128 or codes.max(initial=0) > 127:
        raise BackendError(
            f"output {info.name} is not on the int8 grid of fix point {info.fix_point}: "
            f"the model is not a DPU-style QDQ model"
        )
    return codes.astype(np.int8)
