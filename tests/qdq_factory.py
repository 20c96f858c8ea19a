"""DPU-style QDQ models of one convolution, built directly in ONNX for the emulation tests.

The layout is amd-quark's XINT8 output: QuantizeLinear -> DequantizeLinear on the input, int8 weight and bias
initializers behind DequantizeLinear, Conv [-> Relu] -> QuantizeLinear -> DequantizeLinear on the output; every
scale a power of two, every zero point 0.
"""

from dataclasses import dataclass
from typing import Optional

import numpy as np


@dataclass
class ConvSpec:
    weight: np.ndarray  # int8 [O, C/group, k, k]
    bias: Optional[np.ndarray]  # int8 [O]
    fp_x: int
    fp_w: int
    fp_b: int
    fp_y: int
    relu: bool = False
    group: int = 1

    @property
    def pad(self) -> int:
        return self.weight.shape[-1] // 2


def qdq_conv(spec: ConvSpec, height: int, width: int):
    """The ModelProto of ``spec`` on an input [1, C, height, width]."""
    from onnx import TensorProto, helper, numpy_helper

    channels = spec.weight.shape[1] * spec.group
    z = np.array(0, np.int8)
    inits = {
        "sx": np.array(2.0**-spec.fp_x, np.float32),
        "sw": np.array(2.0**-spec.fp_w, np.float32),
        "sb": np.array(2.0**-spec.fp_b, np.float32),
        "sy": np.array(2.0**-spec.fp_y, np.float32),
        "z": z,
        "wq": spec.weight.astype(np.int8),
    }
    nodes = [
        helper.make_node("QuantizeLinear", ["image", "sx", "z"], ["xq"]),
        helper.make_node("DequantizeLinear", ["xq", "sx", "z"], ["x"]),
        helper.make_node("DequantizeLinear", ["wq", "sw", "z"], ["w"]),
    ]
    conv_inputs = ["x", "w"]
    if spec.bias is not None:
        inits["bq"] = spec.bias.astype(np.int8)
        nodes.append(helper.make_node("DequantizeLinear", ["bq", "sb", "z"], ["b"]))
        conv_inputs.append("b")
    k = spec.weight.shape[-1]
    nodes.append(
        helper.make_node(
            "Conv", conv_inputs, ["y"], kernel_shape=[k, k], pads=[spec.pad] * 4, group=spec.group, name="conv"
        )
    )
    last = "y"
    if spec.relu:
        nodes.append(helper.make_node("Relu", ["y"], ["r"]))
        last = "r"
    nodes += [
        helper.make_node("QuantizeLinear", [last, "sy", "z"], ["yq"]),
        helper.make_node("DequantizeLinear", ["yq", "sy", "z"], ["out"]),
    ]
    graph = helper.make_graph(
        nodes,
        "one_conv",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, channels, height, width])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, spec.weight.shape[0], height, width])],
        [numpy_helper.from_array(v, k) for k, v in inits.items()],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    return model


def exact_conv(spec: ConvSpec, codes: np.ndarray) -> np.ndarray:
    """The DPU's output codes for input codes [1, C, H, W], in int64 numpy: sum, bias at its alignment, shift with
    round half up, saturation, ReLU."""
    x = np.pad(codes.astype(np.int64), ((0, 0), (0, 0), (spec.pad,) * 2, (spec.pad,) * 2))
    k = spec.weight.shape[-1]
    windows = np.lib.stride_tricks.sliding_window_view(x, (k, k), axis=(2, 3))  # [1, C, H, W, k, k]
    w = spec.weight.astype(np.int64)
    out_per_group = w.shape[0] // spec.group
    in_per_group = w.shape[1]
    parts = []
    for g in range(spec.group):
        win = windows[:, g * in_per_group : (g + 1) * in_per_group]
        wg = w[g * out_per_group : (g + 1) * out_per_group]
        parts.append(np.einsum("bchwij,ocij->bohw", win, wg))
    acc = np.concatenate(parts, axis=1)
    bias_shift = spec.fp_x + spec.fp_w - spec.fp_b
    shift = spec.fp_x + spec.fp_w - spec.fp_y
    finer = max(-bias_shift, 0)  # a bias finer than the accumulator: work in units 2**finer smaller
    acc, shift = acc << finer, shift + finer
    if spec.bias is not None:
        acc = acc + (spec.bias.astype(np.int64) << (bias_shift + finer))[None, :, None, None]
    if shift >= 0:
        y = (acc + (1 << shift >> 1)) >> shift  # floor(acc / 2**s + 1/2), as integers
    else:
        y = acc << -shift
    y = np.clip(y, -128, 127)
    return np.maximum(y, 0) if spec.relu else y
