"""Outlier-aware fix points: the border ring of the coarse maps must not set their int8 range.

SuperPoint's H/8 tensors (the backbone output, the head activations, semi and desc) carry extreme
values in the cells along the image border, an effect of zero padding (a descriptor cell norm of
1,654 at a corner against a median of 2.2). A per-tensor MSE calibration over all cells widens the
range for those few cells and leaves every interior cell with a handful of levels: at 480x640 the
stock desc output gets fix point 0 (step 1) and the descriptors collapse. Here each such tensor
gets the power-of-two step that minimises the squared error over the interior cells only (a ring
of ``ring`` cells ignored), never coarser than the calibrator's choice; the border cells saturate.
The DPU limit shift_cut = fp_w + fp_in - fp_out in [0, 16] is kept for every conv.
"""

import math
from typing import Dict, List, Sequence, Tuple

import numpy as np

from ..core.fixed_point import SHIFT_CUT_RANGE, mse_fix_point, squared_error
from ..core.onnx_graph import constant_values, graph_index
from .ptq import QuantizationError


def _scale_inits(model) -> Dict[str, List[str]]:
    """{float tensor: names of the scale initializers of its QuantizeLinear/DequantizeLinear pair}."""
    producers = {o: n for n in model.graph.node for o in n.output}
    out: Dict[str, List[str]] = {}
    for node in model.graph.node:
        if node.op_type == "QuantizeLinear":
            out.setdefault(node.input[0], []).append(node.input[1])
        elif node.op_type == "DequantizeLinear":
            q = producers.get(node.input[0])
            if q is not None and q.op_type == "QuantizeLinear":
                out.setdefault(q.input[0], []).append(node.input[1])
    return {k: sorted(set(v)) for k, v in out.items()}


def fix_points(model) -> Dict[str, int]:
    values = constant_values(model)
    return {t: int(round(-math.log2(float(values[s[0]].reshape(()))))) for t, s in _scale_inits(model).items()}


def set_fix_points(model, overrides: Dict[str, int]) -> None:
    """Rewrite the scales of the given activation tensors in place."""
    from onnx import numpy_helper

    scales = _scale_inits(model)
    inits = {t.name: t for t in model.graph.initializer}
    for tensor, fp in overrides.items():
        for name in scales[tensor]:
            inits[name].CopyFrom(numpy_helper.from_array(np.array(2.0**-fp, np.float32), name))


def conv_shift_cuts(model) -> List[Tuple[str, int]]:
    """(conv, shift_cut) for every Conv whose input, weight and output are quantised."""
    values, producers, consumers = graph_index(model)

    def dq_fp(name):
        node = producers.get(name)
        if node is None or node.op_type != "DequantizeLinear":
            return None
        return int(round(-math.log2(float(values[node.input[1]].reshape(())))))

    cuts = []
    for conv in (n for n in model.graph.node if n.op_type == "Conv"):
        out = conv.output[0]
        nxt = consumers.get(out, [None])[0]
        if nxt is not None and nxt.op_type == "Relu":
            out = nxt.output[0]
            nxt = consumers.get(out, [None])[0]
        fp_in, fp_w = dq_fp(conv.input[0]), dq_fp(conv.input[1])
        if nxt is None or nxt.op_type != "QuantizeLinear" or fp_in is None or fp_w is None:
            continue
        fp_out = int(round(-math.log2(float(values[nxt.input[1]].reshape(())))))
        cuts.append((conv.name, fp_w + fp_in - fp_out))
    return cuts


def _fp32_name(tensor: str) -> str:
    """amd-quark renames a graph output X that it quantises to X_QuantizeLinear_Input."""
    suffix = "_QuantizeLinear_Input"
    return tensor[: -len(suffix)] if tensor.endswith(suffix) else tensor


def interior_fix_points(
    fp32_path, int8_model, images: np.ndarray, ring: int = 1, max_raise: int = 4, strides: Sequence[int] = (8,)
) -> Dict[str, Tuple[int, int, float, float]]:
    """{tensor: (old fp, new fp, interior MSE old, new)} for the activations at 1/stride resolution
    (``strides``), each given the interior-MSE-optimal fix point (finer only, at most ``max_raise``);
    the ring is ``ring`` cells of 8 pixels, i.e. ring * 8 / stride positions of the tensor."""
    import onnx
    import onnxruntime as ort

    fp32 = onnx.load(str(fp32_path))
    current = fix_points(int8_model)
    height, width = images.shape[1:]
    probe = onnx.ModelProto()
    probe.CopyFrom(fp32)
    names = {t: _fp32_name(t) for t in current}
    existing = {o.name for o in probe.graph.output}
    for name in set(names.values()) - existing:
        probe.graph.output.add().name = name
    session = ort.InferenceSession(probe.SerializeToString(), providers=["CPUExecutionProvider"])
    outputs = [o.name for o in session.get_outputs()]
    wanted = set(names.values())
    interiors: Dict[str, List[np.ndarray]] = {}
    for image in images:
        result = dict(zip(outputs, session.run(None, {session.get_inputs()[0].name: image[None, None]})))
        for tensor, name in names.items():
            value = result.get(name)
            if value is None or name not in wanted or value.ndim != 4:
                continue
            stride = height // value.shape[2]
            if stride not in strides or value.shape[2:] != (height // stride, width // stride):
                continue
            r = ring * 8 // stride
            interiors.setdefault(tensor, []).append(value[:, :, r : value.shape[2] - r, r : value.shape[3] - r])
    result = {}
    for tensor, inner in interiors.items():
        old = current[tensor]
        best = mse_fix_point(inner, candidates=range(old, old + max_raise + 1))
        count = sum(a.size for a in inner)
        errors = {fp: sum(squared_error(a, fp) for a in inner) / count for fp in {old, best}}
        result[tensor] = (old, best, errors[old], errors[best])
    return result


def apply_interior_fix_points(
    fp32_path, int8_path, images: np.ndarray, ring: int = 1, strides: Sequence[int] = (8,)
) -> List[str]:
    """Rewrite ``int8_path`` in place with interior-MSE fix points; return what changed (for the report)."""
    import onnx

    model = onnx.load(str(int8_path))
    choices = interior_fix_points(fp32_path, model, images, ring, strides=strides)
    changes = {t: new for t, (old, new, _, _) in choices.items() if new != old}
    # Raise fix points one tensor at a time, backing off where a conv's shift_cut would leave its range.
    applied = []
    for tensor, new in sorted(changes.items()):
        old = choices[tensor][0]
        for fp in range(new, old, -1):
            set_fix_points(model, {tensor: fp})
            if all(SHIFT_CUT_RANGE[0] <= cut <= SHIFT_CUT_RANGE[1] for _, cut in conv_shift_cuts(model)):
                applied.append(
                    f"{tensor}: fix point {old} -> {fp} (interior MSE "
                    f"{choices[tensor][2]:.3g} -> {choices[tensor][3]:.3g})"
                )
                break
            set_fix_points(model, {tensor: old})
    for name, cut in conv_shift_cuts(model):
        if not SHIFT_CUT_RANGE[0] <= cut <= SHIFT_CUT_RANGE[1]:
            raise QuantizationError(f"{name}: shift_cut {cut} outside {SHIFT_CUT_RANGE}")
    from ..core.io import write_bytes_atomic

    write_bytes_atomic(int8_path, model.SerializeToString())
    return applied
