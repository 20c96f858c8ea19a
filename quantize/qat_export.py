"""Export of a QAT checkpoint (quantize/qat/): QDQ ONNX for the emulation, the Vitis AI hand-off, QONNX.

(a) QDQ ONNX, in amd-quark's XINT8 layout (QuantizeLinear/DequantizeLinear pairs, int8, scale
    2**-fix_point, zero point 0; weights and bias stored as int8 ``<name>_quantized`` initializers)
    holding exactly the trained fix points and integer weights, so ``EmulationBackend`` and
    ``superpoint-dpu fidelity`` run it like any PTQ model. Next to it ``…_fp32.onnx``, the FP32
    deployable form of the original weights: the reference QAT is measured against. Low-bit
    variants keep int8 containers and add a Clip after each activation's DequantizeLinear to
    its 2..7-bit range: a measurement model for the emulation, not a DPU model (the DPU is int8 only).
(b) Vitis AI hand-off (``vitis/``): ``deployable_qat.pth``, the deployable form's state dict
    (DeployableSuperPoint keys) with every weight and bias already on its trained int8 grid,
    and ``fix_points.json``, the fix point of every tensor keyed by the deployable module's
    parameter names and by activation role. vai_q_pytorch PTQ of these weights with its fix
    points overwritten by ours (see docs/QAT.md) reproduces the trained model exactly; weights
    on their grid are unchanged by its rounding, whatever its calibration would pick.
(c) QONNX (Brevitas ``export_qonnx``; Quant nodes with bit widths) for FINN, for the low-bit
    variants (and INT8 when asked).
"""

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from ..core.fixed_point import SHIFT_CUT_RANGE, shift_bias_range
from ..core.io import write_bytes_atomic, write_json_atomic
from .ptq import QuantizationError, check_dpu_quantization
from .qat import ALL_CONVS, HEAD_OUTPUT, load_qat_model, shift_report


@dataclass
class QatExport:
    """What was written, and the fix points it holds."""

    checkpoint: str
    bits: str
    size: List[int]
    int8_model: str
    fp32_model: str
    vitis_dir: str
    qonnx_model: Optional[str]
    fix_points: Dict[str, int]
    shifts: List[Dict[str, int]] = field(default_factory=list)
    detector_bias_codes: int = 0  # codes added to convPb's 64 pixel-class biases (quantize/count_calibration.py)

    def to_dict(self) -> Dict:
        return asdict(self)


def param_name(tensor: str) -> Optional[str]:
    """The DeployableSuperPoint parameter of a weight/bias tensor name ("conv1a.affine.bias" -> "adds.conv1a.bias")."""
    conv, rest = tensor.split(".", 1) if "." in tensor else (tensor, "")
    if rest in ("weight", "bias"):
        return f"convs.{conv}.{rest}"
    if rest in ("affine.weight", "affine.bias"):
        return f"adds.{conv}.{rest.split('.')[1]}"
    return None


def integer_codes(values: np.ndarray, fix_point: int, bits: int = 8) -> np.ndarray:
    """clamp(round_half_away(v * 2**fp)) to ``bits`` signed bits, as int8: the DPU's weight/bias codes."""
    from ..core.fixed_point import round_fixed

    lo, hi = -(2 ** (bits - 1)), 2 ** (bits - 1) - 1
    return np.clip(round_fixed(values.astype(np.float64) * 2.0**fix_point, "STD_ROUND"), lo, hi).astype(np.int8)


def activation_range(model, tensor: str) -> Tuple[int, int]:
    """The integer code range of an activation of ``model`` (int8 for the DPU model)."""
    if tensor == "input":
        return -128, 127
    conv = {v: k for k, v in HEAD_OUTPUT.items()}.get(tensor, tensor.split(".")[0])
    bits = model.spec.bits[conv]
    signed = model.spec.dpu or tensor in HEAD_OUTPUT.values() or ".affine." in tensor
    return (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if signed else (0, 2**bits - 1)


def float_deployable(model):
    """DeployableSuperPoint with the QAT model's weights put on their int grids (float32)."""
    import torch
    from torch import nn

    from ..models.deployable import DeployableSuperPoint

    fps = model.fix_points()
    convs, affines = {}, {}

    def on_grid(tensor, values, bits):
        fp = fps[tensor]
        codes = integer_codes(values.detach().cpu().numpy(), fp, bits)
        return torch.from_numpy(codes.astype(np.float32) * np.float32(2.0**-fp))

    for name in ALL_CONVS:
        q = model.convs[name]
        bits = model.spec.bits[name]
        conv = nn.Conv2d(q.in_channels, q.out_channels, q.kernel_size, padding=q.padding, bias=True)
        with torch.no_grad():
            conv.weight.copy_(on_grid(f"{name}.weight", q.weight, bits))
            conv.bias.copy_(on_grid(f"{name}.bias", q.bias, 8))
        convs[name] = conv
        if name in model.affines:
            a = model.affines[name]
            affines[name] = (
                on_grid(f"{name}.affine.weight", a.weight, bits).flatten(),
                on_grid(f"{name}.affine.bias", a.bias, 8),
            )
    return DeployableSuperPoint(convs, affines).float().eval()


def execution_order(affines) -> List[Tuple[str, str]]:
    """(DeployableSuperPoint module, QAT tensor prefix) of every conv in forward order, as the ONNX export lists
    them."""
    from ..models.deployable import BACKBONE, HEADS

    order = []
    for name in BACKBONE + HEADS[0] + HEADS[1]:
        order.append((f"convs.{name}", name))
        if name in affines:
            order.append((f"adds.{name}", f"{name}.affine"))
    return order


def _conv_roles(graph, model) -> Dict[str, Tuple[str, str]]:
    """{Conv node output: (module, tensor prefix)}, matched by forward order and checked by weight shape.

    Matching by order, not by initializer name: the exporter merges identical initializers (two
    low-bit affines whose codes coincide share one name).
    """
    from onnx import numpy_helper

    inits = {t.name: t for t in graph.initializer}
    convs = [n for n in graph.node if n.op_type == "Conv"]
    order = execution_order(model.affine_names)
    if len(convs) != len(order):
        raise QuantizationError(f"the FP32 export has {len(convs)} convs, the QAT model {len(order)}")
    roles = {}
    for node, (module, prefix) in zip(convs, order):
        layer = (model.affines if module.startswith("adds.") else model.convs)[module.split(".")[1]]
        shape = tuple(numpy_helper.to_array(inits[node.input[1]]).shape) if node.input[1] in inits else None
        if shape is not None and shape != tuple(layer.weight.shape):
            raise QuantizationError(f"conv {node.name} of the FP32 export does not match {module} ({shape})")
        roles[node.output[0]] = (module, prefix)
    return roles


def _activation_tensors(graph, roles) -> Dict[str, str]:
    """{ONNX tensor: QAT tensor name} for every activation the DPU quantises, from the exported graph."""
    consumers: Dict[str, list] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    found = {graph.input[0].name: "input"}
    for node in graph.node:
        if node.op_type != "Conv":
            continue
        module, prefix = roles[node.output[0]]
        conv = prefix.split(".")[0]
        out = node.output[0]
        if module.startswith("adds."):
            found[out] = f"{prefix}.act"
        elif conv in HEAD_OUTPUT:
            found[out] = HEAD_OUTPUT[conv]
        else:
            relu = [n for n in consumers.get(out, []) if n.op_type == "Relu"]
            if len(relu) != 1:
                raise QuantizationError(f"conv {conv} is not followed by exactly one Relu in the export")
            found[relu[0].output[0]] = f"{conv}.act"
    for node in graph.node:
        if node.op_type == "MaxPool":  # max-pool keeps its input's grid (amd-quark's align_pool)
            found[node.output[0]] = found[node.input[0]]
    return found


def qdq_model(fp32_path, model):
    """The QDQ ONNX (onnx.ModelProto) of the FP32 export of ``float_deployable(model)`` with the trained fix points."""
    import onnx
    from onnx import helper, numpy_helper

    proto = onnx.load(str(fp32_path))
    graph = proto.graph
    fps = model.fix_points()
    new_inits = []

    def qparams(base, fp):
        scale = numpy_helper.from_array(np.array(2.0**-fp, np.float32), base + "_scale")
        zero = numpy_helper.from_array(np.array(0, np.int8), base + "_zero_point")
        new_inits.extend([scale, zero])
        return scale.name, zero.name

    rename: Dict[str, str] = {}
    roles = _conv_roles(graph, model)
    params = {p.name for n in graph.node if n.op_type == "Conv" for p in graph.initializer if p.name in n.input[1:]}
    keep_inits = [t for t in graph.initializer if t.name not in params]
    weight_nodes = []
    for node in graph.node:
        if node.op_type != "Conv":
            continue
        module, prefix = roles[node.output[0]]
        layer = (model.affines if module.startswith("adds.") else model.convs)[module.split(".")[1]]
        conv = prefix.split(".")[0]
        for slot, kind in ((1, "weight"), (2, "bias")):
            tensor, name = f"{prefix}.{kind}", f"{module}.{kind}"
            bits = 8 if kind == "bias" else model.spec.bits[conv]
            codes = integer_codes(getattr(layer, kind).detach().cpu().numpy(), fps[tensor], bits)
            quantized = numpy_helper.from_array(codes, name + "_quantized")
            new_inits.append(quantized)
            scale, zero = qparams(name, fps[tensor])
            out = name + "_DequantizeLinear_Output"
            weight_nodes.append(
                helper.make_node(
                    "DequantizeLinear", [quantized.name, scale, zero], [out], name=name + "_DequantizeLinear"
                )
            )
            node.input[slot] = out

    acts = _activation_tensors(graph, roles)
    outputs = {o.name for o in graph.output}
    chains = {}
    for onnx_name, tensor in acts.items():
        fp = fps[tensor]
        source = onnx_name + "_QuantizeLinear_Input" if onnx_name in outputs else onnx_name
        base = onnx_name.strip("/").replace("/", "_") if onnx_name not in outputs else onnx_name
        scale, zero = qparams(base, fp)
        q_out, dq_out = (
            base + "_QuantizeLinear_Output",
            (onnx_name if onnx_name in outputs else base + "_DequantizeLinear_Output"),
        )
        chain = []
        lo, hi = activation_range(model, tensor)
        if (lo, hi) != (-128, 127):  # a low-bit code range in the int8 container: clip on the grid, then quantise
            bounds = [
                numpy_helper.from_array(np.array(v * 2.0**-fp, np.float32), f"{base}_clip_{k}")
                for k, v in (("lo", lo), ("hi", hi))
            ]
            new_inits.extend(bounds)
            chain.append(
                helper.make_node(
                    "Clip", [source, bounds[0].name, bounds[1].name], [base + "_clipped"], name=base + "_Clip"
                )
            )
            source = base + "_clipped"
        chain += [
            helper.make_node("QuantizeLinear", [source, scale, zero], [q_out], name=base + "_QuantizeLinear"),
            helper.make_node("DequantizeLinear", [q_out, scale, zero], [dq_out], name=base + "_DequantizeLinear"),
        ]
        chains[onnx_name] = chain
        if onnx_name not in outputs:
            rename[onnx_name] = dq_out
    rebuilt = list(weight_nodes)
    input_name = graph.input[0].name
    rebuilt.extend(chains[input_name])
    for node in graph.node:
        for i, name in enumerate(node.input):
            node.input[i] = rename.get(name, name)
        for i, name in enumerate(node.output):
            if name in outputs:
                node.output[i] = name + "_QuantizeLinear_Input"
        rebuilt.append(node)
        for name in list(node.output):
            original = name[: -len("_QuantizeLinear_Input")] if name.endswith("_QuantizeLinear_Input") else name
            if original in chains and original != input_name:
                rebuilt.extend(chains[original])
    used = {name for node in rebuilt for name in node.input} | outputs
    # the exporter's constants and the Identity aliases of merged initializers now feed nothing
    rebuilt = [n for n in rebuilt if n.op_type not in ("Constant", "Identity") or any(o in used for o in n.output)]
    del graph.node[:]
    graph.node.extend(rebuilt)
    del graph.initializer[:]
    graph.initializer.extend(keep_inits + new_inits)
    return proto


def _export_qonnx(model, path: Path, height: int, width: int) -> None:
    import tempfile

    import torch

    from ..core.errors import require

    require("onnxoptimizer", "qat")
    import onnx
    from brevitas.export import export_qonnx

    model = model.cpu().eval()
    fd, tmp = tempfile.mkstemp(dir=str(path.parent), prefix="." + path.name, suffix=".tmp")
    import os

    os.close(fd)
    try:
        export_qonnx(model, torch.zeros(1, 1, height, width), tmp, dynamo=False)
        write_bytes_atomic(path, _dpu_rounding_in_qonnx(onnx.load(tmp)).SerializeToString())
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _dpu_rounding_in_qonnx(proto):
    """QONNX Quant nodes that round as the trained model does (Brevitas writes "ROUND", ties to even, for all).

    A weight or bias quantiser (its input an initializer) rounds std::round, QONNX's "HALF_UP" (half away from
    zero). An activation rounds floor(x / s + 0.5), which no QONNX mode is: it becomes Quant(x + s / 2) with
    "FLOOR", exact for every x (clipping comes after the rounding in both).
    """
    import numpy as np
    from onnx import helper, numpy_helper

    graph = proto.graph
    initializers = {i.name for i in graph.initializer}
    constants = {n.output[0]: n for n in graph.node if n.op_type == "Constant"}
    values = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    values.update({name: numpy_helper.to_array(n.attribute[0].t) for name, n in constants.items()})
    nodes = []
    for node in graph.node:
        if node.op_type != "Quant":
            nodes.append(node)
            continue
        mode = next(a for a in node.attribute if a.name == "rounding_mode")
        source = node.input[0]
        if source in initializers or source in constants:
            mode.s = b"HALF_UP"
        else:
            half = f"{node.name or source}_dpu_half"
            scale = values[node.input[1]].astype(np.float32)
            graph.initializer.append(numpy_helper.from_array((scale / 2).astype(np.float32), half))
            nodes.append(helper.make_node("Add", [source, half], [f"{half}_out"], name=f"{half}_add"))
            node.input[0] = f"{half}_out"
            mode.s = b"FLOOR"
        nodes.append(node)
    del graph.node[:]
    graph.node.extend(nodes)
    return proto


def vitis_handoff(model, out_dir: Path) -> Path:
    """(b): the deployable state dict on the trained grids and fix_points.json for vai_q_pytorch."""
    import io

    import torch

    out_dir.mkdir(parents=True, exist_ok=True)
    net = float_deployable(model)
    buffer = io.BytesIO()
    torch.save({k: v.clone() for k, v in net.state_dict().items()}, buffer)
    write_bytes_atomic(out_dir / "deployable_qat.pth", buffer.getvalue())
    fps = model.fix_points()
    params = {param_name(t): fps[t] for t in fps if param_name(t)}
    activations = {t: fps[t] for t in fps if not param_name(t)}
    write_json_atomic(
        out_dir / "fix_points.json",
        {
            "bits": model.spec.text,
            "dpu": model.spec.dpu,
            "rounding": {
                "weights": "half away from zero (std::round)",
                "bias": "half away from zero",
                "activations": "half up, floor(x + 0.5)",
            },
            "parameters": params,
            "activations": activations,
            "activation_producers": {t: _producer(t) for t in activations},
            "activation_order": _activation_order(model),
            "shifts": shift_report(model),
        },
    )
    return out_dir


def add_detector_bias_codes(model, codes: int) -> None:
    """Put convPb's bias on its int8 grid and add ``codes`` (may be negative) to its 64 pixel-class codes (the
    dustbin's stays), in the QAT model itself, so that the QDQ model and the Vitis AI hand-off both carry the change
    (quantize/count_calibration.py says why)."""
    import torch

    from .count_calibration import PIXEL_CLASSES

    fp = model.fix_points()["convPb.bias"]
    bias = model.convs["convPb"].bias
    codes_now = integer_codes(bias.detach().cpu().numpy(), fp, 8).astype(np.int64)
    codes_now[:PIXEL_CLASSES] += int(codes)
    if codes_now.min() < -128 or codes_now.max() > 127:
        raise QuantizationError(f"{codes:+d} codes on the detector bias leave the int8 range")
    with torch.no_grad():
        bias.copy_(torch.from_numpy(codes_now.astype(np.float32) * np.float32(2.0**-fp)))


def _activation_order(model) -> List[str]:
    """The quantised activations in forward order (max-pools keep their input's fix point)."""
    from ..models.deployable import BACKBONE, HEADS, POOL_AFTER

    order = ["input"]
    for name in BACKBONE + HEADS[0] + HEADS[1]:
        order.append(HEAD_OUTPUT.get(name, f"{name}.act"))
        if name in model.affine_names:
            order.append(f"{name}.affine.act")
        if name in POOL_AFTER:
            order.append(f"max-pool after {name} (= {order[-1]})")
    return order


def _producer(tensor: str) -> str:
    """Which DeployableSuperPoint module's output an activation is (after the ReLU for units)."""
    if tensor == "input":
        return "input"
    if tensor in HEAD_OUTPUT.values():
        return "convs." + {v: k for k, v in HEAD_OUTPUT.items()}[tensor]
    conv = tensor.split(".")[0]
    return f"adds.{conv}" if ".affine." in tensor else f"relu after convs.{conv}"


def export_qat(
    checkpoint,
    out_dir,
    height: int,
    width: int,
    weights=None,
    qonnx: Optional[bool] = None,
    name: Optional[str] = None,
    detector_bias_codes: int = 0,
) -> QatExport:
    """Write (a) QDQ ONNX + FP32 reference, (b) the Vitis AI hand-off, (c) QONNX (low-bit by default); with
    ``detector_bias_codes`` the detector bias moved by that many codes first (``add_detector_bias_codes``)."""
    import os
    import tempfile

    from ..models.export import check_size, export_onnx
    from ..runtime.emulation import EmulationBackend
    from .ptq import export_deployable

    check_size(height, width)
    model, payload = load_qat_model(checkpoint)
    model = model.cpu().eval()
    if detector_bias_codes:
        add_detector_bias_codes(model, detector_bias_codes)
    for row in shift_report(model) if model.spec.dpu else []:
        low, high = shift_bias_range(row["shift_cut"])
        if not (SHIFT_CUT_RANGE[0] <= row["shift_cut"] <= SHIFT_CUT_RANGE[1] and low <= row["shift_bias"] <= high):
            raise QuantizationError(
                f"{row['conv']}: shift_cut {row['shift_cut']} / shift_bias {row['shift_bias']} "
                f"outside the DPU's limits; the checkpoint was not trained by quantize/qat/"
            )
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = name or f"superpoint_qat_int{model.spec.text}_{height}x{width}"
    int8_path, fp32_path = out_dir / f"{stem}.onnx", out_dir / f"{stem}_fp32.onnx"
    export_deployable(weights, fp32_path, height, width)
    fd, tmp = tempfile.mkstemp(dir=str(out_dir), prefix=".qat_float", suffix=".onnx")
    os.close(fd)
    try:
        export_onnx(float_deployable(model), tmp, height, width, metadata={"form": "deployable, QAT weights"})
        proto = qdq_model(tmp, model)
    finally:
        os.unlink(tmp)
    check_dpu_quantization(proto)
    write_bytes_atomic(int8_path, proto.SerializeToString())
    EmulationBackend(int8_path)  # loads unchanged in the emulation (raises if not)
    vitis = vitis_handoff(model, out_dir / "vitis")
    qonnx_path = None
    if qonnx if qonnx is not None else not model.spec.dpu:
        qonnx_path = out_dir / f"{stem}.qonnx.onnx"
        _export_qonnx(model, qonnx_path, height, width)
    report = QatExport(
        str(checkpoint),
        model.spec.text,
        [height, width],
        str(int8_path),
        str(fp32_path),
        str(vitis),
        str(qonnx_path) if qonnx_path else None,
        model.fix_points(),
        shift_report(model),
        int(detector_bias_codes),
    )
    write_json_atomic(
        out_dir / f"{stem}.qat.json",
        {**report.to_dict(), "training": payload["state"].get("config", {}), "steps": payload["step"]},
    )
    return report


def format_export(report: QatExport) -> str:
    lines = [
        f"QDQ model (emulation, fidelity): {report.int8_model}",
        f"FP32 reference: {report.fp32_model}",
        f"Vitis AI hand-off: {report.vitis_dir}/deployable_qat.pth + fix_points.json",
    ]
    if report.qonnx_model:
        lines.append(f"QONNX (FINN): {report.qonnx_model}")
    if report.detector_bias_codes:
        codes = report.detector_bias_codes
        moved = f"{codes} codes added to" if codes > 0 else f"{-codes} codes taken from"
        lines.append(f"detector bias: {moved} the 64 pixel classes (--match-count)")
    lines.append(
        f"{len(report.fix_points)} tensors at int{report.bits}; semi fix point {report.fix_points['semi']}, "
        f"desc {report.fix_points['desc']}"
    )
    return "\n".join(lines)
