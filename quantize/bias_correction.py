"""Empirical bias correction (``quantize --bias-correction``): each conv's per-channel mean output in INT8 made FP32's.

Per-tensor power-of-two weights, int8 biases and clipped activations do not only add noise, they shift
every channel's mean, and the shifts add up along the network. On the default PTQ model the INT8 semi
logits of the positions that FP32 detects came out several units below FP32's, so whole groups of points
fell under the detection threshold (docs/HELD_OUT.md, "Where the keypoints go"). This pass removes that
shift (the empirical form of the bias correction of Nagel et al., "Data-Free Quantization Through Weight
Equalization and Bias Correction", 2019): for each conv in execution order, the mean over the calibration
images and positions of its output before the ReLU, per channel, is measured in the INT8 model (with the
DPU's rounding, the corrections of the earlier convs applied) and in FP32, and the difference is added to
the conv's bias. One conv at a time, because each correction changes what the later ones see.

It stays exact to the DPU's arithmetic: only the int8 bias codes change, and a bias fix point is lowered
where the corrected bias needs the range, never past the DPU's limit on shift_bias
(``runtime.fixed_point.shift_bias_range``). amd-quark has a BiasCorrection option, but it corrects each
layer against the float layer fed with the same quantised input (so it misses the accumulated shift), caps
the step, and re-quantises the bias with a scale of its own choice; hence this pass.
"""

import math
from typing import Dict, List, Sequence

import numpy as np

from ..core.fixed_point import SHIFT_CUT_RANGE, float2fix, shift_bias_range
from ..core.onnx_graph import graph_index
from .outliers import _fp32_name
from .ptq import QuantizationError


def _fp(values, name: str) -> int:
    return int(round(-math.log2(float(values[name].reshape(())))))


def correctable_convs(model) -> List[Dict[str, object]]:
    """Per quantised Conv with a quantised bias, in graph order: its output tensor, the bias code and scale
    initializers, and the weight / input / output fix points (None where a tensor is not quantised)."""
    values, producers, consumers = graph_index(model)

    def dq(name):
        node = producers.get(name)
        return node if node is not None and node.op_type == "DequantizeLinear" else None

    convs = []
    for conv in (n for n in model.graph.node if n.op_type == "Conv" and len(n.input) == 3):
        bias, weight, x = dq(conv.input[2]), dq(conv.input[1]), dq(conv.input[0])
        if bias is None or weight is None or x is None or bias.input[0] not in values:
            continue
        out = conv.output[0]
        nxt = consumers.get(out, [None])[0]
        if nxt is not None and nxt.op_type == "Relu":
            nxt = consumers.get(nxt.output[0], [None])[0]
        fp_out = _fp(values, nxt.input[1]) if nxt is not None and nxt.op_type == "QuantizeLinear" else None
        convs.append(
            {
                "conv": conv.name,
                "output": out,
                "bias": bias.input[0],
                "bias_scale": bias.input[1],
                "fp_w": _fp(values, weight.input[1]),
                "fp_in": _fp(values, x.input[1]),
                "fp_out": fp_out,
            }
        )
    return convs


def _mean_outputs(model, tensors: Sequence[str], images: np.ndarray, dpu_rounding: bool) -> Dict[str, np.ndarray]:
    """Per-channel means over ``images`` [N, H, W] and positions of the given tensors of ``model``."""
    import onnx
    import onnxruntime as ort

    from ..runtime.emulation import with_dpu_rounding

    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    present = {o.name for o in probe.graph.output}
    for name in tensors:
        if name not in present:
            probe.graph.output.add().name = name
    if dpu_rounding:
        probe = with_dpu_rounding(probe)
    options = ort.SessionOptions()
    options.log_severity_level = 3
    session = ort.InferenceSession(probe.SerializeToString(), options, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    sums = {t: 0.0 for t in tensors}
    for image in images:
        for t, value in zip(tensors, session.run(list(tensors), {name: image[None, None]})):
            sums[t] = sums[t] + value.astype(np.float64).mean(axis=(0, 2, 3))
    return {t: s / len(images) for t, s in sums.items()}


def correct_biases(fp32_model, int8_model, images: np.ndarray) -> List[str]:
    """Correct the biases of the INT8 QDQ ``int8_model`` (an onnx.ModelProto, changed in place) against
    ``fp32_model`` on calibration ``images`` [N, H, W] at the models' size; return one line per conv."""
    from onnx import numpy_helper

    convs = correctable_convs(int8_model)
    fp32_outputs = {o for n in fp32_model.graph.node for o in n.output}
    convs = [c for c in convs if _fp32_name(c["output"]) in fp32_outputs]
    if not convs:
        raise QuantizationError("bias correction found no quantised conv with an int8 bias in the INT8 model")
    reference = _mean_outputs(fp32_model, [_fp32_name(c["output"]) for c in convs], images, dpu_rounding=False)
    inits = {t.name: t for t in int8_model.graph.initializer}
    lines = []
    for c in convs:
        got = _mean_outputs(int8_model, [c["output"]], images, dpu_rounding=True)[c["output"]]
        shift = reference[_fp32_name(c["output"])] - got
        scale = float(numpy_helper.to_array(inits[c["bias_scale"]]).reshape(()))
        old_fp = int(round(-math.log2(scale)))
        corrected = numpy_helper.to_array(inits[c["bias"]]).astype(np.float64) * scale + shift
        fp = old_fp
        if c["fp_out"] is not None:
            low, high = shift_bias_range(c["fp_w"] + c["fp_in"] - c["fp_out"])
        else:
            low, high = shift_bias_range(SHIFT_CUT_RANGE[1])
        lowest_fp = c["fp_w"] + c["fp_in"] - high  # fp_bias = fp_w + fp_in - shift_bias
        while fp > lowest_fp and np.abs(corrected).max() * 2.0**fp > 127.5:
            fp -= 1
        if not low <= c["fp_w"] + c["fp_in"] - fp <= high:
            raise QuantizationError(f"{c['conv']}: no bias fix point within the DPU's shift_bias limits")
        codes = float2fix(corrected, fp, 8, "STD_ROUND")
        inits[c["bias"]].CopyFrom(numpy_helper.from_array(codes, c["bias"]))
        inits[c["bias_scale"]].CopyFrom(numpy_helper.from_array(np.array(2.0**-fp, np.float32), c["bias_scale"]))
        moved = f", bias fix point {old_fp} -> {fp}" if fp != old_fp else ""
        lines.append(f"{c['conv']}: mean shift up to {np.abs(shift).max():.3g} removed{moved}")
    return lines
