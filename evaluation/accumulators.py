"""Where the float emulation can differ from the DPU: conv accumulators at or above 2^24.

The emulation (runtime/emulation.py) runs each conv in float32 on values of the int8 grid. A sum of int8 products
is exact in float32 only while the integer accumulator stays below 2^24. Here every conv of a QDQ model is
recomputed from the emulation's own input to it, in float64 on the integer codes (exact: every partial sum is an
integer below 2^53, as the DPU's integer accumulator is). For each conv the report gives the largest |accumulator|,
the fraction of outputs at or above 2^24, and how many output codes the float32 path gives differently from the
exact computation with the same DPU rounding (floor(x + 0.5), saturated).
"""

from dataclasses import asdict, dataclass
from typing import Dict, List, Sequence

import numpy as np
from tqdm import tqdm

from ..runtime.emulation import fix_point_of, with_dpu_rounding

LIMIT = 2**24


@dataclass
class ConvAccumulators:
    conv: str
    max_accumulator: float
    fraction_at_or_above_2_24: float
    outputs: int
    codes_differing: int


def _conv_specs(model) -> List[Dict]:
    """Per Conv node: its input/weight/bias DQ nodes' tensors and fix points, the Q node it ends in, and Relu."""
    from onnx import numpy_helper

    graph = model.graph
    values = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    producer = {o: n for n in graph.node for o in n.output}
    users: Dict[str, list] = {}
    for n in graph.node:
        for i in n.input:
            users.setdefault(i, []).append(n)
    specs = []
    for node in graph.node:
        if node.op_type != "Conv":
            continue
        dq_x, dq_w, dq_b = (producer[name] for name in node.input[:3])
        out, relu = node.output[0], False
        follower = users.get(out, [None])[0]
        if follower is not None and follower.op_type == "Relu":
            relu, out = True, follower.output[0]
            follower = users.get(out, [None])[0]
        attrs = {a.name: a for a in node.attribute}
        specs.append(
            {
                "name": node.name or out,
                "input": node.input[0],
                "pre_q": out,
                "fp_x": fix_point_of(float(values[dq_x.input[1]]), dq_x.name),
                "w": values[dq_w.input[0]].astype(np.float64),
                "fp_w": fix_point_of(float(values[dq_w.input[1]]), dq_w.name),
                "b": values[dq_b.input[0]].astype(np.float64),
                "fp_b": fix_point_of(float(values[dq_b.input[1]]), dq_b.name),
                "fp_y": fix_point_of(float(values[follower.input[1]]), follower.name),
                "relu": relu,
                "group": int(attrs["group"].i) if "group" in attrs else 1,
                "pad": list(attrs["pads"].ints)[0] if "pads" in attrs else 0,
            }
        )
    return specs


def _codes(values: np.ndarray, fix_point: int) -> np.ndarray:
    return np.clip(np.floor(values * 2.0**fix_point + 0.5), -128, 127)


def accumulator_report(model_path, images: Sequence[np.ndarray], progress: bool = False) -> List[ConvAccumulators]:
    """The per-conv report over ``images`` ([H, W] float in [0, 1] at the model's size, or the model's own NCHW).

    About 8 s an image at 480x640 on 2 cores (the float64 convs), so ``progress`` shows a bar."""
    import onnx
    import onnxruntime as ort
    import torch

    model = onnx.load(str(model_path))
    specs = _conv_specs(model)
    probe = with_dpu_rounding(model)
    for spec, conv in zip(specs, [n for n in probe.graph.node if n.op_type == "Conv"]):
        spec["input"] = conv.input[0]  # the rewrite renames the activations' dequantised tensors
    existing = {o.name for o in probe.graph.output}
    wanted = [n for s in specs for n in (s["input"], s["pre_q"])]
    for name in dict.fromkeys(wanted):
        if name not in existing:
            probe.graph.output.add().name = name
    options = ort.SessionOptions()
    options.log_severity_level = 3
    session = ort.InferenceSession(probe.SerializeToString(), options, providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    totals = {s["name"]: [0.0, 0, 0, 0] for s in specs}  # max |acc|, count >= 2^24, outputs, differing codes
    for image in tqdm(images, desc="accumulators", unit="image", disable=not progress):
        feed = (image if image.ndim == 4 else image[None, None]).astype(np.float32)
        got = dict(zip(names, session.run(None, {session.get_inputs()[0].name: feed})))
        for s in specs:
            x = torch.from_numpy(np.rint(got[s["input"]].astype(np.float64) * 2.0 ** s["fp_x"]))
            acc = torch.nn.functional.conv2d(x, torch.from_numpy(s["w"]), padding=s["pad"], groups=s["group"]).numpy()
            real = acc * 2.0 ** -(s["fp_x"] + s["fp_w"]) + (s["b"] * 2.0 ** -s["fp_b"])[None, :, None, None]
            exact = _codes(np.maximum(real, 0) if s["relu"] else real, s["fp_y"])
            v = got[s["pre_q"]].astype(np.float32)
            floated = np.clip(np.floor(v * np.float32(2.0 ** s["fp_y"]) + np.float32(0.5)), -128, 127)
            t = totals[s["name"]]
            t[0] = max(t[0], float(np.abs(acc).max()))
            t[1] += int((np.abs(acc) >= LIMIT).sum())
            t[2] += acc.size
            t[3] += int((exact != floated).sum())
    return [ConvAccumulators(n, t[0], t[1] / t[2], t[2], t[3]) for n, t in totals.items()]


@dataclass
class OutputBytes:
    """How many output bytes of the integer emulation differ from the float path's, over the images."""

    images: int
    semi_differing: int
    desc_differing: int
    semi_bytes: int
    desc_bytes: int


def compare_emulations(model_path, images: Sequence[np.ndarray], progress: bool = False) -> OutputBytes:
    """Run both emulations (integer, and float on the int8 grid) on ``images`` ([H, W] in [0, 1]) and count the
    int8 output codes that differ."""
    from ..runtime.emulation import EmulationBackend
    from ..runtime.preprocess import quantize_input

    integer = EmulationBackend(model_path)
    floated = EmulationBackend(model_path, arithmetic="float")
    counts = {"semi": [0, 0], "desc": [0, 0]}
    for image in tqdm(images, desc="output bytes", unit="image", disable=not progress):
        x = quantize_input(image, integer.input.fix_point)
        a, b = integer.run(x), floated.run(x)
        for role, c in counts.items():
            c[0] += int((a[role] != b[role]).sum())
            c[1] += a[role].size
    return OutputBytes(len(images), counts["semi"][0], counts["desc"][0], counts["semi"][1], counts["desc"][1])


def format_report(rows: List[ConvAccumulators]) -> str:
    lines = [f"{'conv':<24} {'max |acc|':>12} {'>= 2^24':>9} {'codes differing':>16}"]
    for r in rows:
        lines.append(
            f"{r.conv[:24]:<24} {r.max_accumulator:>12.0f} {100 * r.fraction_at_or_above_2_24:>8.4f}% "
            f"{r.codes_differing:>9} of {r.outputs}"
        )
    return "\n".join(lines)


def to_dicts(rows: List[ConvAccumulators]) -> List[Dict]:
    return [asdict(r) for r in rows]
