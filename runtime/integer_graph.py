"""The integer emulation graph: a DPU-style QDQ model rewritten so that onnxruntime computes on the int8 codes.

Every activation is a uint8 tensor of codes: a tensor after ReLU holds its int8 code as it is (zero point 0, values
0..127), every other one holds code + 128 (zero point 128). Each ``DequantizeLinear -> Conv [-> Relu] ->
QuantizeLinear`` becomes one integer convolution whose int32 accumulator is exact:

- **fast path**, ``QLinearConv``. Its int8 weights run as they are (u8s8) where a probe finds that kernel exact on
  this CPU (VNNI's ``vpdpbusd`` is; AVX2's ``vpmaddubsw`` saturates pairs of products in int16), else as uint8
  codes + 128 with zero point 128 (u8u8, exact everywhere, slower). The bias is added at its alignment into the int32
  accumulator, ``bias * 2**(fx + fw - fb)``. onnxruntime requantises with float32 ``round(acc * scale)`` (ties to
  even); the DPU computes ``floor(acc * 2**-s + 0.5)``. Two changes make them agree for 0 <= s <= 14: the scale is
  the next float32 above ``2**-s``, which moves a tie up and nothing else (its effect is at most 2 ulp, below the
  ``2**-s`` spacing of the accumulator's values), and an output without ReLU gets 128 added through the bias
  (``128 * 2**s``), so that every value in range is positive when it is rounded. uint8 saturation at 0 is then
  the ReLU (or the int8 saturation at -128); a ReLU output is clipped to 127 after. The exhaustive check is
  ``tests/test_integer_emulation.py``; the same probe (``kernels()``) runs on every machine before the fast path is
  used, and without it every layer takes the exact path.
  A bias finer than the accumulator (``fb > fx + fw``, the rule in low-bit models: an 8-bit bias on a 4-bit weight
  grid) is aligned by scaling the weights by ``2**(fb - fx - fw)`` and the shift with them, where the scaled weights
  still fit int8: the accumulator and the bias are then the DPU's, times the same power of two.
- **exact path** for any other layer (s outside [0, 14], or a fine bias whose weights cannot be scaled):
  ``ConvInteger`` (int32) and the requantisation in float64, which holds every int32 and every bias exactly.

Max-pool runs on the codes (the offset keeps their order). The graph's outputs are uint8 with their zero point.
"""

import functools
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np

from ..core.errors import ModelError
from ..core.onnx_graph import graph_index

FAST_SHIFTS = range(0, 15)  # shift_cut values whose QLinearConv requantisation is exact (see the module docstring)
RELU_ZERO, SIGNED_ZERO = 0, 128
WEIGHT_KINDS = ("s8", "u8", "exact")


@dataclass(frozen=True)
class IntegerLayer:
    """One rewritten convolution: its name, shift s = fx + fw - fy, ReLU, and which path computes it."""

    name: str
    shift: int
    relu: bool
    path: str  # "fast" (QLinearConv) or "exact" (ConvInteger + float64)


@dataclass
class IntegerGraph:
    """The rewritten model, its layers, and each graph output's zero point."""

    model: object
    layers: List[IntegerLayer]
    output_zero: Dict[str, int]
    input_name: str


def _fix_point(scale, what: str) -> int:
    from .emulation import fix_point_of

    scale = np.asarray(scale)
    if scale.size != 1:
        raise ModelError(f"{what}: per-channel scales are not the DPU's scheme")
    return fix_point_of(float(scale.reshape(())), what)


class _Graph:
    """Read-only views of a QDQ graph: values of initializers and constants, producers and consumers."""

    def __init__(self, model):
        self.values, self.producer, self.consumers = graph_index(model)

    def only_consumer(self, name: str, op_type: str):
        users = self.consumers.get(name, [])
        if len(users) != 1 or users[0].op_type != op_type:
            got = [u.op_type for u in users]
            raise ModelError(
                f"{name}: expected one {op_type} after it, found {got}; the integer emulation takes DPU-style QDQ "
                f"layers only (EmulationBackend(..., arithmetic='float') runs any QDQ model)"
            )
        return users[0]

    def dequantized(self, name: str, what: str) -> Tuple[str, int]:
        """(quantised source, fix point) of a DequantizeLinear output."""
        node = self.producer.get(name)
        if node is None or node.op_type != "DequantizeLinear":
            raise ModelError(f"{what} does not come from a DequantizeLinear (not a QDQ model)")
        zero = self.values.get(node.input[2]) if len(node.input) > 2 else None
        if zero is not None and np.any(zero != 0):
            raise ModelError(f"{what}: zero point {zero} is not 0; the DPU's int8 is symmetric")
        return node.input[0], _fix_point(self.values[node.input[1]], what)

    def quantizer(self, name: str, what: str) -> Tuple[object, int, Tuple[int, int]]:
        """The QuantizeLinear reading ``name``, its fix point, and the code range: (-128, 127), or narrower where a
        Clip on the grid comes first (the low-bit QAT variants)."""
        users = self.consumers.get(name, [])
        clip = users[0] if len(users) == 1 and users[0].op_type == "Clip" else None
        node = self.only_consumer(clip.output[0] if clip is not None else name, "QuantizeLinear")
        fp = _fix_point(self.values[node.input[1]], what)
        if clip is None:
            return node, fp, (-128, 127)
        bounds = [self.values.get(b) for b in clip.input[1:3]]
        codes = [None if b is None else float(np.asarray(b).reshape(())) * 2.0**fp for b in bounds]
        if len(codes) != 2 or any(c is None or c != round(c) for c in codes):
            raise ModelError(f"{clip.name}: a Clip before {node.name} must have constant bounds on its int8 grid")
        return node, fp, (max(int(codes[0]), -128), min(int(codes[1]), 127))


def _attributes(node) -> Dict[str, object]:
    from onnx import helper

    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def integer_graph(model, weights: Optional[str] = None) -> IntegerGraph:
    """The integer emulation of a DPU-style QDQ model (ModelError naming the node where it cannot be built).

    ``weights``: "s8", "u8" or "exact" (every layer on the exact path); None takes what ``kernels()`` finds exact.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    weights = weights or kernels()
    if weights not in WEIGHT_KINDS:
        raise ValueError(f"weights must be one of {WEIGHT_KINDS}, got {weights!r}")
    g = _Graph(model)
    source = model.graph
    nodes, inits, layers = [], [], []
    zero: Dict[str, int] = {}  # codes tensor (a QuantizeLinear output) -> its zero point in the integer graph

    def const(name: str, value) -> str:
        inits.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    input_name = source.input[0].name
    first, fp_in, limits = g.quantizer(input_name, f"input {input_name}")
    codes_in = input_name + "_codes"
    zero[first.output[0]] = SIGNED_ZERO
    _clip_codes(nodes, const, codes_in, first.output[0], limits, SIGNED_ZERO)

    def codes_of(name: str, what: str) -> Tuple[str, int]:
        codes, fp = g.dequantized(name, what)
        if codes not in zero:
            raise ModelError(f"{what}: its codes {codes} are not computed by a supported layer")
        return codes, fp

    for node in source.node:
        if node.op_type == "Conv":
            layer = _convolution(g, node, codes_of, zero, nodes, const, weights)
            layers.append(layer)
        elif node.op_type == "MaxPool":
            codes, fp = codes_of(node.input[0], f"{node.name} input")
            quant, fp_out, limits = g.quantizer(node.output[0], f"{node.name} output")
            if fp_out != fp:
                raise ModelError(f"{node.name}: max-pool changes the fix point ({fp} -> {fp_out})")
            pooled = quant.output[0] + "_pooled"
            nodes.append(helper.make_node("MaxPool", [codes], [pooled], name=node.name, **_attributes(node)))
            zero[quant.output[0]] = zero[codes]
            _clip_codes(nodes, const, pooled, quant.output[0], limits, zero[codes])
        elif node.op_type in ("QuantizeLinear", "DequantizeLinear", "Relu", "Clip", "Constant"):
            continue  # folded into the layers above
        else:
            raise ModelError(
                f"{node.name}: {node.op_type} has no integer emulation "
                f"(EmulationBackend(..., arithmetic='float') runs any QDQ model)"
            )
    outputs, output_zero = [], {}
    for out in source.output:
        codes, _ = codes_of(out.name, f"output {out.name}")
        nodes.append(helper.make_node("Identity", [codes], [out.name]))
        output_zero[out.name] = zero[codes]
        shape = [d.dim_value for d in out.type.tensor_type.shape.dim]
        outputs.append(helper.make_tensor_value_info(out.name, TensorProto.UINT8, shape))
    shape = [d.dim_value for d in source.input[0].type.tensor_type.shape.dim]
    graph = helper.make_graph(
        nodes,
        source.name + "_integer",
        [helper.make_tensor_value_info(codes_in, TensorProto.UINT8, shape)],
        outputs,
        inits,
    )
    rewritten = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    rewritten.ir_version = min(model.ir_version, 8) if model.ir_version else 8
    onnx.checker.check_model(rewritten)
    return IntegerGraph(rewritten, layers, output_zero, codes_in)


def _clip_codes(nodes, const, source: str, target: str, limits: Tuple[int, int], zero: int) -> None:
    """``target`` = ``source`` (uint8 codes + zero) clipped to the code range ``limits``; a rename where the uint8
    range already is it (codes -128..127 with zero 128)."""
    from onnx import helper

    low, high = limits[0] + zero, limits[1] + zero
    if (low, high) == (0, 255):
        nodes.append(helper.make_node("Identity", [source], [target]))
        return
    lo, hi = const(target + "_lo", np.uint8(low)), const(target + "_hi", np.uint8(high))
    nodes.append(helper.make_node("Clip", [source, lo, hi], [target]))


def _convolution(g: _Graph, node, codes_of, zero, nodes, const, weights: str) -> IntegerLayer:
    """Append the integer form of DQ -> Conv [-> Relu] -> Q to ``nodes``; return what it is."""
    from onnx import helper

    name = node.name or node.output[0]
    codes, fx = codes_of(node.input[0], f"{name} input")
    w_codes, fw = g.dequantized(node.input[1], f"{name} weight")
    weight = g.values.get(w_codes)
    if weight is None or weight.dtype != np.int8:
        raise ModelError(f"{name}: the weight must be an int8 initializer")
    bias = np.zeros(weight.shape[0], np.int64)
    fb: Optional[int] = None
    if len(node.input) > 2 and node.input[2]:
        b_codes, fb = g.dequantized(node.input[2], f"{name} bias")
        bias = np.asarray(g.values[b_codes]).astype(np.int64)
    after = g.consumers.get(node.output[0], [])
    relu = len(after) == 1 and after[0].op_type == "Relu"
    quant, fy, (low, high) = g.quantizer(after[0].output[0] if relu else node.output[0], f"{name} output")
    if relu:
        low, high = max(low, 0), max(high, 0)
    out = quant.output[0]
    shift = fx + fw - fy
    bias_shift = fx + fw - (fb if fb is not None else fx + fw)
    attrs = _attributes(node)
    out_zero = RELU_ZERO if relu else SIGNED_ZERO
    base = out + "_int"
    x_zero = const(base + "_xz", np.uint8(zero[codes]))
    lift = max(-bias_shift, 0)  # a bias finer than the accumulator: scale the weights by 2**lift, if they fit
    lifted = weight.astype(np.int64) << lift
    fits = lifted.min(initial=0) >= -128 and lifted.max(initial=0) <= 127
    fast = weights != "exact" and fits and shift + lift in FAST_SHIFTS
    if fast and lift:
        weight, shift_used, bias_shift = lifted.astype(np.int8), shift + lift, 0
    else:
        shift_used = shift
    if fast and weights == "s8":
        w_name, w_zero = const(base + "_w", weight), const(base + "_wz", np.int8(0))
    else:
        w_name = const(base + "_w", (weight.astype(np.int16) + 128).astype(np.uint8))
        w_zero = const(base + "_wz", np.uint8(128))
    if fast:
        acc_bias = bias << bias_shift
        if not relu:
            acc_bias = acc_bias + (128 << shift_used)
        if np.abs(acc_bias).max(initial=0) >= 2**31:
            raise ModelError(f"{name}: the aligned bias does not fit int32")
        scale = np.float32(2.0**-shift_used)
        if shift_used > 0:
            scale = np.nextafter(scale, np.float32(np.inf))
        one = const(base + "_one", np.float32(1.0))
        inputs = [codes, one, x_zero, w_name, const(base + "_ws", scale), w_zero, one, const(base + "_yz", np.uint8(0))]
        inputs.append(const(base + "_b", acc_bias.astype(np.int32)))
        target = base + "_wide"
        nodes.append(helper.make_node("QLinearConv", inputs, [target], name=name, **attrs))
    else:
        acc = base + "_acc"
        nodes.append(helper.make_node("ConvInteger", [codes, w_name, x_zero, w_zero], [acc], name=name, **attrs))
        nodes.append(helper.make_node("Cast", [acc], [acc + "_f64"], to=11))
        real_bias = bias.astype(np.float64) * 2.0**bias_shift  # exact: a power-of-two multiple of an integer
        steps = [
            ("Add", const(base + "_b", real_bias.reshape(1, -1, 1, 1))),
            ("Mul", const(base + "_scale", np.float64(2.0**-shift))),
            ("Add", const(base + "_half", np.float64(0.5))),
        ]
        current = acc + "_f64"
        for i, (op, operand) in enumerate(steps):
            nodes.append(helper.make_node(op, [current, operand], [f"{base}_s{i}"]))
            current = f"{base}_s{i}"
        nodes.append(helper.make_node("Floor", [current], [base + "_floor"]))
        lo, hi = const(base + "_lo", np.float64(low)), const(base + "_hi", np.float64(high))
        nodes.append(helper.make_node("Clip", [base + "_floor", lo, hi], [base + "_codes"]))
        nodes.append(
            helper.make_node("Add", [base + "_codes", const(base + "_zy", np.float64(out_zero))], [base + "_u"])
        )
        nodes.append(helper.make_node("Cast", [base + "_u"], [out], to=2))
        zero[out] = out_zero
        return IntegerLayer(name, shift, relu, "exact")
    _clip_codes(nodes, const, target, out, (low, high), out_zero)
    zero[out] = out_zero
    return IntegerLayer(name, shift, relu, "fast")


def _probe_biases(shift: int) -> np.ndarray:
    """Biases that put the probe's accumulators on, and next to, every rounding tie of the output range."""
    half = 2 ** max(shift - 1, 0)
    near = np.array([0, 1, half - 1, half, half + 1, 2**shift - 1])
    steps = np.arange(-2, 258, dtype=np.int64) * 2**shift
    ties = (steps[:, None] + near[None, :]).ravel()
    return np.concatenate([ties, -ties, ties + PROBE_PAIRS * 128 * 255])


PROBE_PAIRS = 4  # input channels of the probe: x = 255 on all of them makes a u8s8 kernel's int16 pair sums saturate


def _probe_model(weights: str):
    """One 1x1 QLinearConv per fast shift, all weights -128, on a 2x2 input with x = 255, 0 and 1 at its pixels."""
    from onnx import TensorProto, helper, numpy_helper

    nodes, inits, outputs = [], [], []
    for shift in FAST_SHIFTS:
        bias = _probe_biases(shift)
        w, w_zero = np.full((bias.size, PROBE_PAIRS, 1, 1), -128, np.int8), np.int8(0)
        if weights == "u8":
            w, w_zero = np.zeros(w.shape, np.uint8), np.uint8(128)
        scale = np.float32(2.0**-shift)
        if shift > 0:
            scale = np.nextafter(scale, np.float32(np.inf))
        named = {"w": w, "ws": scale, "wz": w_zero, "b": bias.astype(np.int32)}
        inits += [numpy_helper.from_array(np.asarray(v), f"{k}{shift}") for k, v in named.items()]
        inputs = ["x", "one", "xz", f"w{shift}", f"ws{shift}", f"wz{shift}", "one", "yz", f"b{shift}"]
        nodes.append(helper.make_node("QLinearConv", inputs, [f"y{shift}"]))
        outputs.append(helper.make_tensor_value_info(f"y{shift}", TensorProto.UINT8, [1, bias.size, 2, 2]))
    inits += [numpy_helper.from_array(np.asarray(v), k) for k, v in (("one", np.float32(1)), ("xz", np.uint8(0)))]
    inits.append(numpy_helper.from_array(np.asarray(np.uint8(0)), "yz"))
    x_info = helper.make_tensor_value_info("x", TensorProto.UINT8, [1, PROBE_PAIRS, 2, 2])
    model = helper.make_model(
        helper.make_graph(nodes, "probe", [x_info], outputs, inits), opset_imports=[helper.make_opsetid("", 13)]
    )
    model.ir_version = 8
    return model


def probe_exact(weights: str) -> bool:
    """Whether QLinearConv with these weights computes clamp(floor(acc * 2**-s + 0.5), 0, 255) for every fast shift."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3
    options.intra_op_num_threads = 1
    x = np.zeros((1, PROBE_PAIRS, 2, 2), np.uint8)
    x[0, :, 0, 0], x[0, 0, 0, 1] = 255, 1
    session = ort.InferenceSession(
        _probe_model(weights).SerializeToString(), options, providers=["CPUExecutionProvider"]
    )
    got = session.run(None, {"x": x})
    products = -128 * x.astype(np.int64).sum(axis=1)  # [1, 2, 2]: the accumulator of every channel before its bias
    for shift, y in zip(FAST_SHIFTS, got):
        acc = products[:, None] + _probe_biases(shift).reshape(1, -1, 1, 1)
        if not np.array_equal(y, np.clip(np.floor(acc / 2.0**shift + 0.5), 0, 255)):
            return False
    return True


@functools.lru_cache(maxsize=None)
def kernels() -> str:
    """The fastest weight kind whose QLinearConv is exact on this machine ("s8", "u8"), else "exact" (probed once)."""
    return next((kind for kind in ("s8", "u8") if probe_exact(kind)), "exact")
