"""Per-tensor quantisation sensitivity: quantise one tensor at a time, the rest in float.

For every tensor of the INT8 model (activation, weight, bias) a copy of the FP32 model gets just
that tensor on its int8 grid, and the outputs are compared with FP32: SQNR of semi and desc, and the
median cosine of the normalised coarse descriptors. The weak layers are the ones whose single
quantisation already drops the outputs.

An activation gets the INT8 model's fix point, rounded half up as on the DPU. A weight or bias gets
the INT8 model's own value (``int8_constants``): for plain PTQ that is FP32's value rounded to the
grid, but a QAT model was trained, and AdaRound or bias correction moved codes, so rounding FP32's
values to that model's fix points would score a network nobody deployed (a QAT model's learnt fix
point clips FP32 values it no longer has). Without those values, FP32's are rounded half away from zero.
"""

from dataclasses import asdict, dataclass
from typing import Dict, Iterable, List, Optional, Sequence

import numpy as np
from tqdm import tqdm

from ..core.fixed_point import fix2float, float2fix
from ..core.onnx_graph import graph_index
from .ptq import _QUANTIZED, QuantizationError, QuantizedTensor


@dataclass
class Sensitivity:
    tensor: str
    kind: str
    fix_point: int
    sqnr_semi_db: float
    sqnr_desc_db: float
    desc_cosine: float

    def to_dict(self) -> Dict:
        return asdict(self)


def sqnr_db(reference: np.ndarray, test: np.ndarray) -> float:
    """10 log10(sum ref^2 / sum (ref - test)^2); inf when equal."""
    ref = reference.astype(np.float64)
    noise = float(np.sum((ref - test.astype(np.float64)) ** 2))
    signal = float(np.sum(ref**2))
    return float("inf") if noise == 0 else 10.0 * np.log10(max(signal, 1e-300) / noise)


def coarse_cosine(desc_a: np.ndarray, desc_b: np.ndarray) -> float:
    """Median cosine between the L2-normalised coarse descriptors of two [.., C, H, W] maps."""
    a = desc_a.reshape(desc_a.shape[-3], -1).astype(np.float64)
    b = desc_b.reshape(desc_b.shape[-3], -1).astype(np.float64)
    num = (a * b).sum(0)
    den = np.linalg.norm(a, axis=0) * np.linalg.norm(b, axis=0)
    return float(np.median(num / np.maximum(den, 1e-30)))


def _on_grid(values: np.ndarray, fix_point: int) -> np.ndarray:
    """FP32 constants rounded half away from zero to the int8 grid of ``fix_point`` and clipped to it."""
    return fix2float(float2fix(values, fix_point, 8, "STD_ROUND"), fix_point)


def int8_constants(int8_model) -> Dict[str, np.ndarray]:
    """The dequantised weights and biases of a QDQ ``int8_model``, keyed by their float names (as in the FP32 model).

    A constant is stored as int8 data (amd-quark's ``<name>_quantized``, the QAT export) or as float data behind a
    QuantizeLinear (rounded here as onnxruntime does, half to even).
    """
    values, producers, _ = graph_index(int8_model)
    out = {}
    for node in int8_model.graph.node:
        if node.op_type != "DequantizeLinear":
            continue
        scale = float(np.asarray(values[node.input[1]]).reshape(()))
        source, quant = node.input[0], producers.get(node.input[0])
        if quant is not None and quant.op_type == "QuantizeLinear" and quant.input[0] in values:
            source = quant.input[0]
            codes = np.clip(np.rint(values[source] / scale), -128, 127)
        elif source in values:
            codes = values[source]
        else:
            continue
        name = source[: -len(_QUANTIZED)] if source.endswith(_QUANTIZED) else source
        out[name] = (codes.astype(np.float64) * scale).astype(np.float32)
    return out


def constants_moved(fp32_model, constants: Dict[str, np.ndarray], tensors: Sequence[QuantizedTensor]) -> List[str]:
    """The weights and biases whose INT8 value is more than one grid step from FP32's rounded to the grid (and
    clipped to it): the model was trained, or AdaRound / bias correction moved them, so their rows measure that
    change together with the rounding."""
    from onnx import numpy_helper

    fp32 = {t.name: numpy_helper.to_array(t) for t in fp32_model.graph.initializer}
    moved = []
    for t in tensors:
        if t.kind == "activation" or t.name not in fp32 or t.name not in constants:
            continue
        if np.abs(constants[t.name] - _on_grid(fp32[t.name], t.fix_point)).max(initial=0.0) > 1.5 * 2.0**-t.fix_point:
            moved.append(t.name)
    return moved


def constants_note(moved: Sequence[str]) -> str:
    """One line saying which rows of a table measure more than rounding."""
    return (
        f"{len(moved)} weights and biases of the INT8 model are more than one grid step from FP32's (a trained model, "
        "AdaRound or bias correction): their rows use the INT8 model's own values, so they measure that change "
        "together with the rounding"
    )


def _with_one_quantized(model, tensor: QuantizedTensor, constants: Optional[Dict[str, np.ndarray]] = None):
    """A copy of the FP32 ONNX ``model`` with ``tensor`` alone put on its int8 grid (None if absent): a weight or
    bias takes its value from ``constants`` (``int8_constants``) when given."""
    import onnx
    from onnx import helper, numpy_helper

    m = onnx.ModelProto()
    m.CopyFrom(model)
    inits = {t.name: t for t in m.graph.initializer}
    if tensor.kind != "activation":
        init = inits.get(tensor.name)
        if init is None:
            return None
        values = numpy_helper.to_array(init)
        if constants is not None and tensor.name in constants:
            q = constants[tensor.name]
            if q.shape != values.shape:
                raise QuantizationError(
                    f"{tensor.name} has shape {q.shape} in the INT8 model and {values.shape} in the FP32 model: "
                    "pass the FP32 model the INT8 model was made from"
                )
            q = q.astype(values.dtype)
        else:
            q = _on_grid(values, tensor.fix_point).astype(values.dtype)
        init.CopyFrom(numpy_helper.from_array(q, init.name))
        return m
    produced = {o for n in m.graph.node for o in n.output} | {i.name for i in m.graph.input}
    if tensor.name not in produced:
        return None
    scale = numpy_helper.from_array(np.array(2.0**-tensor.fix_point, np.float32), tensor.name + "_sens_scale")
    zero = numpy_helper.from_array(np.array(0, np.int8), tensor.name + "_sens_zero")
    m.graph.initializer.extend([scale, zero])
    q_out, dq_out = tensor.name + "_sens_q", tensor.name + "_sens_dq"
    for node in m.graph.node:
        for i, name in enumerate(node.input):
            if name == tensor.name:
                node.input[i] = dq_out
    for out in m.graph.output:
        if out.name == tensor.name:
            return None
    nodes = [
        helper.make_node("QuantizeLinear", [tensor.name, scale.name, zero.name], [q_out]),
        helper.make_node("DequantizeLinear", [q_out, scale.name, zero.name], [dq_out]),
    ]
    # Insert right after the producer so the graph stays topologically sorted.
    position = next((k + 1 for k, n in enumerate(m.graph.node) if tensor.name in n.output), 0)
    for k, node in enumerate(nodes):
        m.graph.node.insert(position + k, node)
    return m


def with_quantized(model, tensors: Sequence[QuantizedTensor], constants: Optional[Dict[str, np.ndarray]] = None):
    """``model`` with each of ``tensors`` on its int8 grid (the ones it lacks skipped); ``model`` itself if none.
    ``constants``: the INT8 model's weights and biases (``int8_constants``)."""
    for tensor in tensors:
        variant = _with_one_quantized(model, tensor, constants)
        model = model if variant is None else variant
    return model


def _session(model_proto):
    import onnxruntime as ort

    from ..runtime.emulation import with_dpu_rounding

    model_proto = with_dpu_rounding(model_proto)  # the DPU's half-up rounding, as in the emulation
    options = ort.SessionOptions()
    options.log_severity_level = 3  # errors only: a variant's unused scale initializers are not worth a warning each
    return ort.InferenceSession(model_proto.SerializeToString(), options, providers=["CPUExecutionProvider"])


def heads_session(model_proto):
    """A function image [H, W] -> semi [1, 65, H/8, W/8] (float) of the ONNX ``model_proto``."""
    session = _session(model_proto)
    name = session.get_inputs()[0].name
    return lambda image: session.run(["semi"], {name: image[None, None]})[0]


def _run(model_proto, images: np.ndarray):
    session = _session(model_proto)
    name = session.get_inputs()[0].name
    return [session.run(["semi", "desc"], {name: im[None, None]}) for im in images]


def sensitivity_table(
    fp32_path,
    tensors: Sequence[QuantizedTensor],
    images: np.ndarray,
    progress: bool = True,
    constants: Optional[Dict[str, np.ndarray]] = None,
) -> List[Sensitivity]:
    """One row per quantised tensor, on ``images`` [N, H, W]; sorted from most to least harmful. ``constants``:
    the INT8 model's weights and biases (``int8_constants``)."""
    import onnx

    model = onnx.load(str(fp32_path))
    reference = _run(model, images)
    rows = []
    unique = list({t.name: t for t in tensors}.values())
    for tensor in tqdm(unique, desc="per-tensor sensitivity", unit="tensor", disable=not progress):
        variant = _with_one_quantized(model, tensor, constants)
        if variant is None:
            continue
        outputs = _run(variant, images)
        semi = [sqnr_db(r[0], o[0]) for r, o in zip(reference, outputs)]
        desc = [sqnr_db(r[1], o[1]) for r, o in zip(reference, outputs)]
        cos = [coarse_cosine(r[1][0], o[1][0]) for r, o in zip(reference, outputs)]
        rows.append(
            Sensitivity(
                tensor.name,
                tensor.kind,
                tensor.fix_point,
                float(np.mean(semi)),
                float(np.mean(desc)),
                float(np.mean(cos)),
            )
        )
    return sorted(rows, key=lambda r: min(r.sqnr_semi_db, r.sqnr_desc_db))


def format_table(rows: Iterable[Sensitivity], limit: int = 15) -> str:
    lines = [f"{'tensor':<44} {'kind':<10} {'fp':>3} {'semi dB':>8} {'desc dB':>8} {'desc cos':>8}"]
    for r in list(rows)[:limit]:
        lines.append(
            f"{r.tensor[:44]:<44} {r.kind:<10} {r.fix_point:>3} {r.sqnr_semi_db:>8.1f} "
            f"{r.sqnr_desc_db:>8.1f} {r.desc_cosine:>8.3f}"
        )
    return "\n".join(lines)
