"""Will this xmodel run SuperPoint on this board under pynq_dpu? The verdict, a text summary and a JSON report.

What pynq_dpu 2.5 does with a compiled xmodel (docs/TOOLCHAIN.md, "pynq_dpu 2.5"): it takes the root's DPU children,
asserts
there is exactly one, silently drops CPU subgraphs, and VART aborts the whole process when the DPU subgraph's
fingerprint does not match the overlay's. Each of these is checked here, before the file reaches VART.

Board-side module: imports only the standard library (and xmodel.py: numpy, protobuf; overlays/boards.py).
"""

from collections import Counter
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

from ..core.contract import CELL, DESC_CHANNELS, SEMI_CHANNELS
from ..overlays.boards import BOARDS, BoardOverlay, get_board
from .xmodel import XModel, XSubgraph, XTensor


def fingerprint_hex(fingerprint: Optional[int]) -> str:
    return "none" if fingerprint is None else f"0x{fingerprint:x}"


def version_label(versions: List[str]) -> str:
    """["3.0", "3.5"] -> "Vitis AI 3.0/3.5"."""
    return "Vitis AI " + "/".join(versions) if versions else "an unknown Vitis AI version or DPU"


# ---------------------------------------------------------------------------------------------------------------
# What a CPU subgraph does

_PLUMBING = {
    "fix2float",
    "float2fix",
    "fix",
    "data",
    "data-fix",
    "const",
    "const-fix",
    "upload",
    "download",
    "reshape",
    "reshape-fix",
    "identity",
}
_KNOWN = {
    "softmax": "softmax",
    "l2_normalize": "L2 normalisation",
    "depth_to_space": "depth-to-space",
    "pixel_shuffle": "depth-to-space (pixel shuffle)",
}


@dataclass(frozen=True)
class CpuWork:
    """A CPU subgraph: the op types it holds, what they amount to, and what pynq_dpu's ignoring it means."""

    name: str
    op_types: Tuple[str, ...]
    what: str
    consequence: str
    only_conversion: bool  # True when it just turns the DPU's int8 output into float32


def describe_cpu_subgraph(model: XModel, subgraph: XSubgraph) -> CpuWork:
    """Name the work in a CPU subgraph (softmax, custom op, ...) apart from int8/float conversions."""
    types = tuple(sorted(Counter(model.ops[n].type for n in subgraph.all_ops)))
    work = [t for t in types if t not in _PLUMBING]
    if not work:
        what = "converts int8 to float32 (" + ", ".join(types) + ")"
        return CpuWork(
            subgraph.name,
            types,
            what,
            "harmless: the runtime dequantises the DPU's int8 output itself with the tensor's fix_point",
            True,
        )
    parts = []
    for t in work:
        if t in _KNOWN:
            parts.append(_KNOWN[t])
        elif "not defined by XIR" in model.op_defs.get(t, ""):
            parts.append(f"custom op {t!r}")
        else:
            parts.append(f"op {t!r} (left to the CPU by the compiler)")
    what = "; ".join(parts)
    if "softmax" in work:
        consequence = (
            "the runtime gets the raw logits, never the softmax: use softmax placement 'ps' or "
            "'ps-sparse', and remove the softmax from the model before quantising"
        )
    else:
        consequence = "its result is never computed on the board unless the runtime implements it on the PS"
    return CpuWork(subgraph.name, types, what, consequence, False)


# ---------------------------------------------------------------------------------------------------------------
# The verdict


@dataclass
class Verdict:
    """Whether pynq_dpu on ``board`` can run this xmodel as SuperPoint; problems say what to do, notes inform."""

    board: str
    overlay_vitis_ai: str
    expected_fingerprint: int
    ok: bool = False
    problems: List[str] = field(default_factory=list)
    notes: List[str] = field(default_factory=list)
    fingerprint_ok: Optional[bool] = None  # None: no DPU subgraph to check
    vitis_ai: Optional[str] = None  # the Vitis AI version(s) the DPU fingerprints say made it: "2.5", "3.0/3.5"
    input: Optional[XTensor] = None
    semi: Optional[XTensor] = None
    desc: Optional[XTensor] = None
    cpu_work: List[CpuWork] = field(default_factory=list)


def deployment_verdict(model: XModel, board: str = "kv260", overlay_vitis_ai: Optional[str] = None) -> Verdict:
    """Check ``model`` against what pynq_dpu needs on ``board`` (whose overlay is from ``overlay_vitis_ai``,
    by default the prebuilt DPU-PYNQ 2.5 one) and against SuperPoint's raw-head shapes."""
    spec = get_board(board)
    overlay = overlay_vitis_ai or spec.overlay_vitis_ai
    verdict = Verdict(
        board=spec.name, overlay_vitis_ai=overlay, expected_fingerprint=spec.expected_fingerprint(overlay)
    )  # ConfigError when unknown
    if not model.compiled:
        verdict.problems.append(
            f"{model.path.name} is a quantised, not compiled, xmodel (its root subgraph has no USER/DPU/CPU "
            f"children): compile it with `superpoint-dpu compile --xmodel {model.path.name} --board {spec.name} "
            f"--vai {overlay} --out compiled`, which runs vai_c_xir with {spec.name}'s arch file (fingerprint "
            f"{fingerprint_hex(verdict.expected_fingerprint)}) in the Vitis AI {overlay} docker, or prints the "
            "docker commands where vai_c_xir is not installed"
        )
        return verdict
    dpus = model.by_device("DPU")
    _check_fingerprints(model, spec, verdict, dpus)
    if len(dpus) != 1:
        verdict.problems.append(
            f"{len(dpus)} DPU subgraphs ({', '.join(s.name for s in dpus) or 'none'}): pynq_dpu's load_model asserts "
            "exactly one (a bare AssertionError). Make the whole network DPU-compatible so that vai_c_xir puts it "
            "in one DPU subgraph: end the model at the raw heads, no unsupported or custom ops in between"
        )
    _check_cpu_subgraphs(model, verdict)
    if dpus:
        _check_superpoint_io(model, dpus[0], verdict, several=len(dpus) > 1)
    verdict.ok = not verdict.problems
    return verdict


def _check_fingerprints(model: XModel, spec: BoardOverlay, verdict: Verdict, dpus: List[XSubgraph]) -> None:
    """One problem per distinct wrong fingerprint, naming the DPU subgraphs that carry it."""
    expected = verdict.expected_fingerprint
    groups: Dict[Optional[int], List[str]] = {}
    for s in dpus:
        groups.setdefault(s.dpu_fingerprint, []).append(repr(s.name))
    made = sorted({"/".join(spec.versions_of(fp)) for fp in groups if fp is not None} - {""})
    verdict.vitis_ai = ", ".join(made) if made else None
    verdict.fingerprint_ok = (set(groups) == {expected}) if dpus else None
    for fp, names in groups.items():
        which = ("DPU subgraph " if len(names) == 1 else "DPU subgraphs ") + ", ".join(names)
        made_by = spec.versions_of(fp) if fp is not None else []
        if fp == expected:
            verdict.notes.append(
                f"{which}: fingerprint {fingerprint_hex(fp)} ({spec.dpu_label}, Vitis AI "
                f"{verdict.overlay_vitis_ai}) matches the {spec.name} overlay"
            )
        elif fp is None:
            verdict.problems.append(
                f"{which} without a dpu_fingerprint attribute: the file is damaged or not "
                "made by vai_c_xir; compile it again"
            )
        elif made_by:
            verdict.problems.append(
                f"{which}: fingerprint {fingerprint_hex(fp)}, written by {version_label(made_by)}; the {spec.name} "
                f"overlay (Vitis AI {verdict.overlay_vitis_ai}) expects {fingerprint_hex(expected)}. VART would stop "
                "with 'CHECK fingerprint fail' and abort, killing the Python process (the Jupyter kernel dies "
                f"without a message). Recompile the *_int.xmodel with vai_c_xir in the Vitis AI "
                f"{verdict.overlay_vitis_ai} docker, or use an overlay built with {version_label(made_by)}"
            )
        else:
            dpu_names = sorted({s.dpu_name or "?" for s in dpus if s.dpu_fingerprint == fp})
            verdict.problems.append(
                f"{which}: fingerprint {fingerprint_hex(fp)} (dpu_name {', '.join(dpu_names)}), which no known "
                f"Vitis AI release writes for {spec.dpu_label}; the {spec.name} overlay expects "
                f"{fingerprint_hex(expected)} and VART would abort. "
                f"Compile again with `superpoint-dpu compile --board {spec.name}`, which uses its arch file"
            )
    if model.compiler_version:
        verdict.notes.append(f"libs_info: compiled by xcompiler {model.compiler_version}")


def _check_cpu_subgraphs(model: XModel, verdict: Verdict) -> None:
    dpu_ops = {n for s in model.by_device("DPU") for n in s.all_ops}
    users = model.consumers()
    for s in model.by_device("CPU"):
        work = describe_cpu_subgraph(model, s)
        verdict.cpu_work.append(work)
        feeds_dpu = any(user in dpu_ops for name in s.all_ops for user in users[name])
        text = f"CPU subgraph {s.name!r} ({work.what}): pynq_dpu silently ignores it and runs only the DPU subgraph; "
        if feeds_dpu:
            verdict.problems.append(
                text + "a DPU subgraph takes its output, so that DPU subgraph would read a "
                "buffer nobody fills. Replace these ops by DPU-supported ones"
            )
        else:
            verdict.notes.append(text + work.consequence)


def _check_superpoint_io(model: XModel, dpu: XSubgraph, verdict: Verdict, several: bool) -> None:
    where = f"DPU subgraph {dpu.name!r}" + (" (the first of several)" if several else "")
    user_ops = {n for s in model.by_device("USER") for n in s.all_ops}
    if len(dpu.inputs) != 1:
        shapes = ", ".join(_tensor_text(t) for t in dpu.inputs) or "none"
        verdict.problems.append(
            f"{where} has {len(dpu.inputs)} inputs ({shapes}); SuperPoint has one, the grey image [1, H, W, 1]"
        )
        return
    x = verdict.input = dpu.inputs[0]
    if x.producer not in user_ops:
        verdict.problems.append(
            f"{where} takes its input {x.name!r} from op {x.producer!r}, not from the graph "
            "input: pynq_dpu would not run what produces it"
        )
    if len(x.shape) != 4 or x.shape[0] != 1 or x.shape[3] != 1:
        verdict.problems.append(
            f"{where} input {x.name!r} is {list(x.shape)}; SuperPoint's is NHWC [1, H, W, 1] "
            "(one grey channel, batch 1)"
        )
        return
    h, w = x.shape[1], x.shape[2]
    if h <= 0 or w <= 0 or h % CELL or w % CELL:
        verdict.problems.append(
            f"{where} input is {h}x{w} (HxW), which is not a positive multiple of {CELL}; "
            "export the model at a size such as 480x640"
        )
    _check_int8(where, x, verdict)
    by_channels: Dict[int, List[XTensor]] = {}
    for t in dpu.outputs:
        by_channels.setdefault(t.shape[-1] if t.shape else -1, []).append(t)
    for role, channels in (("semi", SEMI_CHANNELS), ("desc", DESC_CHANNELS)):
        found = by_channels.get(channels, [])
        if len(found) != 1:
            verdict.problems.append(
                f"{where} has {len(found)} outputs with {channels} channels ({role}); SuperPoint needs exactly one. "
                f"Its outputs are: {', '.join(_tensor_text(t) for t in dpu.outputs) or 'none'}"
            )
            continue
        t = found[0]
        setattr(verdict, role, t)
        want = [1, h // CELL, w // CELL, channels]
        if list(t.shape) != want:
            verdict.problems.append(
                f"{where} output {t.name!r} ({role}) is {list(t.shape)}; for a {h}x{w} input it must be {want}"
            )
        _check_int8(where, t, verdict)
    extra = [t for t in dpu.outputs if t not in (verdict.semi, verdict.desc)]
    if extra and verdict.semi is not None and verdict.desc is not None:
        verdict.problems.append(
            f"{where} has outputs beyond semi and desc: "
            f"{', '.join(_tensor_text(t) for t in extra)}; export only the two raw heads"
        )


def _check_int8(where: str, t: XTensor, verdict: Verdict) -> None:
    if t.data_type != "XINT8" or t.fix_point is None:
        verdict.problems.append(
            f"{where} tensor {t.name!r} is {t.data_type} with fix_point {t.fix_point}; the DPU "
            "exchanges int8 tensors (XINT8) with a fix_point"
        )


def _tensor_text(t: XTensor) -> str:
    fp = "" if t.fix_point is None else f" fix_point {t.fix_point}"
    return f"{t.name} {list(t.shape)} {t.data_type}{fp}"


# ---------------------------------------------------------------------------------------------------------------
# Reports


def graph_inputs(model: XModel) -> List[Tuple[XTensor, Optional[int]]]:
    """Each input op's tensor, with its fix point (in a *_int.xmodel: that of the ``fix`` op that reads it)."""
    users = model.consumers()
    result = []
    for op in model.ops.values():
        if op.type not in ("data", "data-fix"):
            continue
        fp = op.output.fix_point
        if fp is None:
            fixes = [model.ops[u].output.fix_point for u in users[op.name] if model.ops[u].type == "fix"]
            fp = fixes[0] if fixes else None
        result.append((op.output, fp))
    return result


def format_summary(model: XModel, verdict: Optional[Verdict] = None) -> str:
    """A human-readable report: graph, subgraph tree with devices and fingerprints, tensors, and the verdict."""
    types = Counter(op.type for op in model.ops.values())
    made = f", compiled by xcompiler {model.compiler_version}" if model.compiler_version else ""
    lines = [
        f"xmodel   {model.path} ({model.size:,} bytes)",
        f"graph    {model.graph_name}: {len(model.ops)} ops{made}",
        "op types " + ", ".join(f"{t} {n}" for t, n in types.most_common()),
    ]
    if model.compiled:
        lines.append("subgraphs (root's children, in file order):")
        for s in model.subgraphs:
            lines += _subgraph_lines(model, s)
    else:
        fps = sorted(
            {
                op.attrs["fix_point"]
                for op in model.ops.values()
                if op.type == "fix" and isinstance(op.attrs.get("fix_point"), int)
            }
        )
        span = f", fix points {fps[0]}..{fps[-1]}" if fps else ""
        lines.append(
            f"quantised, not compiled: root subgraph {model.root.name!r} without children; "
            f"{types.get('fix', 0)} fix ops{span}, {types.get('const', 0)} const ops"
        )
        lines.append("inputs:")
        lines += [
            f"  {_tensor_text(t)}" + (f" -> fix_point {fp}" if fp is not None and t.fix_point is None else "")
            for t, fp in graph_inputs(model)
        ]
        lines.append("outputs:")
        lines += [f"  {_tensor_text(t)}" for t in model.graph_outputs]
    if verdict is not None:
        state = "OK" if verdict.ok else "NOT DEPLOYABLE"
        lines.append(
            f"verdict for {verdict.board} (overlay of Vitis AI {verdict.overlay_vitis_ai}, expects "
            f"fingerprint {fingerprint_hex(verdict.expected_fingerprint)}): {state}"
        )
        lines += [f"  problem: {p}" for p in verdict.problems]
        lines += [f"  note: {n}" for n in verdict.notes]
    return "\n".join(lines)


def _subgraph_lines(model: XModel, s: XSubgraph) -> List[str]:
    head = f"  {s.device or '?':4} {s.name}  ({len(s.all_ops)} op{'' if len(s.all_ops) == 1 else 's'}"
    if s.children:
        head += f", {len(s.children)} child subgraphs"
    head += ")"
    lines = [head]
    if s.device == "DPU":
        fp = s.dpu_fingerprint
        made_by = (
            version_label(BOARDS["kv260"].versions_of(fp)) if fp is not None else "no fingerprint"
        )  # every board here is a B4096
        lines.append(f"       {s.dpu_name or 'unnamed DPU'}, fingerprint {fingerprint_hex(fp)} ({made_by})")
    elif s.device == "CPU":
        lines.append(f"       does: {describe_cpu_subgraph(model, s).what}")
    lines += [f"       in   {_tensor_text(t)}" for t in s.inputs]
    lines += [f"       out  {_tensor_text(t)}" for t in s.outputs]
    return lines


def _tensor_json(t: XTensor) -> dict:
    return {
        "name": t.name,
        "shape": list(t.shape),
        "data_type": t.data_type,
        "bit_width": t.bit_width,
        "fix_point": t.fix_point,
        "producer": t.producer,
    }


def _subgraph_json(model: XModel, s: XSubgraph) -> dict:
    out = {
        "name": s.name,
        "device": s.device,
        "ops": len(s.all_ops),
        "children": len(s.children),
        "inputs": [_tensor_json(t) for t in s.inputs],
        "outputs": [_tensor_json(t) for t in s.outputs],
    }
    if s.device == "DPU":
        out.update(dpu_name=s.dpu_name, dpu_fingerprint=fingerprint_hex(s.dpu_fingerprint))
    if s.device == "CPU":
        out["does"] = describe_cpu_subgraph(model, s).what
    return out


def to_json(model: XModel, verdict: Optional[Verdict] = None) -> dict:
    """The summary as a JSON-serialisable dict (fingerprints as hex strings)."""
    report = {
        "file": str(model.path),
        "size": model.size,
        "graph_name": model.graph_name,
        "compiled": model.compiled,
        "compiler_version": model.compiler_version,
        "ops": len(model.ops),
        "op_types": dict(Counter(op.type for op in model.ops.values()).most_common()),
        "subgraphs": [_subgraph_json(model, s) for s in model.subgraphs],
        "inputs": [dict(_tensor_json(t), fix_point=fp) for t, fp in graph_inputs(model)],
        "outputs": [_tensor_json(t) for t in model.graph_outputs],
    }
    if verdict is not None:
        report["verdict"] = {
            "board": verdict.board,
            "overlay_vitis_ai": verdict.overlay_vitis_ai,
            "expected_fingerprint": fingerprint_hex(verdict.expected_fingerprint),
            "ok": verdict.ok,
            "fingerprint_ok": verdict.fingerprint_ok,
            "vitis_ai": verdict.vitis_ai,
            "problems": list(verdict.problems),
            "notes": list(verdict.notes),
            "input": _tensor_json(verdict.input) if verdict.input else None,
            "semi": _tensor_json(verdict.semi) if verdict.semi else None,
            "desc": _tensor_json(verdict.desc) if verdict.desc else None,
        }
    return report
