"""DpuBackend: a compiled SuperPoint xmodel on the board's DPU, through pynq_dpu and VART.

Everything that can make VART abort the process is checked in Python first (docs/TOOLCHAIN.md, "xir and VART on
the board"): the file is read with our own xmodel reader and judged against the board's overlay (fingerprint,
exactly one DPU subgraph, the SuperPoint shapes) before ``load_model`` ever sees it, because VART checks the
fingerprint only when the first frame runs, and then aborts. Tensor attributes are read only after ``has_attr``
(``get_attr`` of a missing key aborts too). Buffers are int8, C-contiguous, of the exact tensor shapes,
allocated once per runner; the input is quantised on the host (half up, saturated), because VART's float32 path
truncates without saturation. Outputs come in tensor-name order, so semi and desc are told apart by channel count.

A VART runner keeps a raw pointer into its xir.Graph, so the backend holds the Graph of its runners for as long
as it lives (``overlay.graph`` is replaced by the next ``load_model``). ``threads`` creates one runner per thread:
the edge runner's ``execute_async`` is synchronous and releases the GIL, and two calls on one runner abort, so
each runner serves one call at a time. For softmax placement ``ps-int8``, the trailing CPU subgraph of a model-zoo style
xmodel (fix2float -> softmax -> float2fix) is run on the PS exactly as its attributes say, because pynq_dpu drops
CPU subgraphs; ``notes`` says what ran where.

Board-side module: numpy at import; pynq_dpu, vart and xir are imported inside the functions that use them.
"""

import queue
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from ..core.contract import DESC_CHANNELS, SEMI_CHANNELS
from ..core.errors import BackendError, ConfigError, XModelError, require
from ..core.fixed_point import SOFTMAX_FIX_POINT, ModelSoftmax
from ..core.pathlike import PathLike
from ..core.tensors import TensorInfo
from .backends import check_input

_PASS_THROUGH = {"fix2float", "download", "identity", "reshape", "reshape-fix"}


def softmax_recipe(
    xmodel, semi_name: str, semi_fix_point: int, default_fix_point: int = SOFTMAX_FIX_POINT
) -> ModelSoftmax:
    """What the xmodel's CPU subgraph does after the DPU's semi output, or the model-zoo recipe when it has none.

    Follows the softmax op's input back through conversions to a DPU output (which must be semi), and takes the
    output fix point and rounding from the float2fix/fix op that consumes the softmax, if any.
    """
    softmaxes = [s for s in xmodel.by_device("CPU") for n in s.all_ops if xmodel.ops[n].type == "softmax"]
    ops = [xmodel.ops[n] for s in softmaxes for n in s.all_ops if xmodel.ops[n].type == "softmax"]
    if not ops:
        return ModelSoftmax(
            semi_fix_point,
            default_fix_point,
            "DPU_ROUND",
            f"the xmodel has no softmax; the model-zoo recipe fix2float -> softmax -> float2fix "
            f"(fix point {default_fix_point}) runs on the PS",
        )
    if len(ops) > 1:
        raise XModelError(f"{xmodel.path.name} has {len(ops)} softmax ops in CPU subgraphs; SuperPoint has one")
    op = ops[0]
    axis = op.attrs.get("axis", -1)
    if axis not in (-1, 3):
        raise XModelError(
            f"{xmodel.path.name}: softmax {op.name!r} runs over axis {axis}; SuperPoint's runs over "
            "the 65 channels (axis -1 of the NHWC tensor)"
        )
    source = op.input_ops[0] if op.input_ops else ""
    while source in xmodel.ops and xmodel.ops[source].type in _PASS_THROUGH and xmodel.ops[source].input_ops:
        if xmodel.ops[source].output.name == semi_name:
            break
        source = xmodel.ops[source].input_ops[0]
    if source not in xmodel.ops or xmodel.ops[source].output.name != semi_name:
        raise XModelError(
            f"{xmodel.path.name}: softmax {op.name!r} does not take the DPU's semi output "
            f"{semi_name!r} (it traces back to {source!r}); cannot run it on the PS"
        )
    users = [xmodel.ops[u] for u in xmodel.consumers().get(op.name, [])]
    fixers = [u for u in users if u.type in ("float2fix", "fix")]
    where = f"CPU subgraph {softmaxes[0].name!r}"
    if not fixers:
        return ModelSoftmax(
            semi_fix_point,
            None,
            "DPU_ROUND",
            f"the xmodel's {where} (fix2float -> softmax, float32 out) runs on the PS",
        )
    fixer = fixers[0]
    fix_point = fixer.attrs.get("fix_point", fixer.output.fix_point)
    if not isinstance(fix_point, int):
        raise XModelError(f"{xmodel.path.name}: {fixer.type} {fixer.name!r} after the softmax has no fix_point")
    mode = str(fixer.attrs.get("round_mode", "DPU_ROUND"))
    if mode not in ("DPU_ROUND", "STD_ROUND", "PY3_ROUND"):
        raise XModelError(f"{xmodel.path.name}: {fixer.type} {fixer.name!r} rounds with unknown mode {mode!r}")
    return ModelSoftmax(
        semi_fix_point,
        fix_point,
        mode,
        f"the xmodel's {where} (fix2float -> softmax -> {fixer.type} fix point {fix_point}, "
        f"{mode}) runs on the PS, as its attributes say; pynq_dpu would have ignored it",
    )


def check_deployable(path: PathLike, board: Optional[str] = None, vitis_ai: Optional[str] = None):
    """(xmodel, verdict) when the file will run as SuperPoint on the board's overlay; XModelError otherwise,
    listing every problem and its fix. Called before the file is handed to VART."""
    from ..compile.inspect_xmodel import deployment_verdict
    from ..compile.xmodel import read_xmodel
    from ..overlays.boards import BOARDS, detect_board, get_board

    path = Path(path)
    if path.suffix != ".xmodel":
        raise XModelError(
            f"{path} does not end in .xmodel: pynq_dpu's load_model takes only compiled .xmodel "
            "files (compile the *_int.xmodel with `superpoint-dpu compile`)"
        )
    try:
        xmodel = read_xmodel(path)  # a random or truncated file is refused first, on any machine
    except XModelError as exc:
        raise XModelError(f"{exc}; copy the compiled xmodel again from vai_c_xir's output folder") from None
    try:
        spec = get_board(board) if board else detect_board()
    except ConfigError as exc:
        raise ConfigError(
            f"the dpu backend runs only on a board with a DPU (one of {', '.join(BOARDS)}), through pynq_dpu, and "
            f"this machine is not one that can be told apart: {exc}. On a PC, run the same model in the DPU "
            "emulation: --backend int8 with the INT8 QDQ model (`superpoint-dpu quantize`)"
        ) from None
    verdict = deployment_verdict(xmodel, spec.name, vitis_ai)
    if not verdict.ok:
        problems = "\n".join(f"  - {p}" for p in verdict.problems)
        raise XModelError(
            f"{path.name} would not run as SuperPoint on the {spec.title} overlay (Vitis AI "
            f"{verdict.overlay_vitis_ai}); refused before VART sees it:\n{problems}"
        )
    return xmodel, verdict


def _dpu_subgraph(graph, name: str):
    """The one DPU subgraph of the xir.Graph ``graph``, the way pynq_dpu finds it; the caller keeps ``graph``."""
    root = graph.get_root_subgraph()
    children = [] if root.is_leaf else root.toposort_child_subgraph()
    dpus = [c for c in children if c.has_attr("device") and c.get_attr("device").upper() == "DPU"]
    if len(dpus) != 1:
        raise BackendError(f"xir finds {len(dpus)} DPU subgraphs in {name}, expected 1")
    return dpus[0]


def _fix_point(tensor, role: str) -> int:
    """A VART tensor's fix_point, asking has_attr first: get_attr of a missing key aborts the process."""
    has = getattr(tensor, "has_attr", None)
    fix_point = tensor.get_attr("fix_point") if has is not None and has("fix_point") else None
    if not isinstance(fix_point, int):
        raise BackendError(
            f"VART tensor {tensor.name!r} ({role}) has no fix_point attribute; the xmodel was not "
            "compiled by vai_c_xir for a DPU (compile the *_int.xmodel with `superpoint-dpu compile`)"
        )
    return fix_point


@dataclass
class _Slot:
    """One runner with its own buffers: input first, outputs in the runner's (tensor-name) order."""

    runner: object
    inputs: List[np.ndarray]
    outputs: List[np.ndarray]
    roles: List[str]


class DpuBackend:
    """The compiled xmodel on the DPU through pynq_dpu (int8 NHWC in and out, fix points from VART).

    ``overlay`` is a loaded ``pynq_dpu.DpuOverlay`` (default: the board's, via overlays.load_overlay);
    ``board`` defaults to the detected one; ``vitis_ai`` is the overlay's Vitis AI version (default 2.5).
    """

    name = "dpu"

    def __init__(
        self,
        model: PathLike,
        overlay=None,
        board: Optional[str] = None,
        threads: int = 1,
        vitis_ai: Optional[str] = None,
        bitstream: Optional[PathLike] = None,
    ):
        if not isinstance(threads, int) or threads < 1:
            raise BackendError(f"threads must be a positive integer (one runner each), got {threads!r}")
        self.model_path = Path(model)
        xmodel, verdict = check_deployable(self.model_path, board, vitis_ai)
        self.board = verdict.board
        from ..overlays.boards import load_overlay, xclbin_for_vart

        self.notes: List[str] = []
        if overlay is None:
            overlay = load_overlay(self.board, bitstream)
        note = xclbin_for_vart(overlay)
        if note:
            self.notes.append(note)
        try:
            overlay.load_model(str(self.model_path))
        except AssertionError as exc:
            raise BackendError(
                f"pynq_dpu refused {self.model_path.name} (it asserts exactly one DPU subgraph): "
                f"{exc or 'AssertionError'}"
            ) from exc
        except (RuntimeError, OSError, ValueError) as exc:
            raise BackendError(f"pynq_dpu could not load {self.model_path.name}: {exc}") from exc
        self.overlay = overlay
        self._graph = getattr(overlay, "graph", None)  # the runners point into it: keep it as long as they live
        if self._graph is None:
            self._graph = require("xir", "board").Graph.deserialize(str(self.model_path))
        runners = [overlay.runner]
        if threads > 1:
            vart = require("vart", "board")
            subgraph = _dpu_subgraph(self._graph, self.model_path.name)
            runners += [vart.Runner.create_runner(subgraph, "run") for _ in range(threads - 1)]
        self._slots: "queue.Queue[_Slot]" = queue.Queue()
        for runner in runners:
            self._slots.put(self._slot(runner, verdict))
        self.threads = threads
        self.input, self.outputs = self._describe(runners[0])
        self.fixed_size = tuple(self.input.shape[1:3])
        self.notes.insert(
            0,
            f"{self.model_path.name}: one DPU subgraph, fingerprint checked against the "
            f"{self.board} overlay; {threads} runner(s)",
        )
        try:
            self.softmax: Optional[ModelSoftmax] = softmax_recipe(
                xmodel, verdict.semi.name, self.outputs["semi"].fix_point
            )
            self.notes.append("softmax placement ps-int8: " + self.softmax.source)
        except XModelError as exc:
            self.softmax = None
            self.notes.append(f"softmax placement ps-int8 is not available: {exc}")

    @staticmethod
    def _tensor_info(tensor, role: str) -> TensorInfo:
        return TensorInfo(tensor.name, tuple(int(d) for d in tensor.dims), "int8", _fix_point(tensor, role))

    def _slot(self, runner, verdict) -> _Slot:
        ins, outs = runner.get_input_tensors(), runner.get_output_tensors()
        if len(ins) != 1 or len(outs) != 2:
            raise BackendError(f"the DPU runner has {len(ins)} inputs and {len(outs)} outputs; SuperPoint has 1 and 2")
        roles = []
        for t in outs:
            channels = int(t.dims[-1])
            role = {SEMI_CHANNELS: "semi", DESC_CHANNELS: "desc"}.get(channels)
            if role is None or role in roles:
                raise BackendError(
                    f"cannot tell the DPU outputs apart by channel count: "
                    f"{[(o.name, list(o.dims)) for o in outs]}; expected 65 (semi) and 256 (desc)"
                )
            roles.append(role)
        expected = {"input": verdict.input, "semi": verdict.semi, "desc": verdict.desc}
        for role, tensor in [("input", ins[0])] + list(zip(roles, outs)):
            want = expected[role]
            fix_point = _fix_point(tensor, role)
            if list(tensor.dims) != list(want.shape) or fix_point != want.fix_point:
                raise BackendError(
                    f"VART's {role} tensor {tensor.name!r} is {list(tensor.dims)} fix_point "
                    f"{fix_point}, but the xmodel says {list(want.shape)} fix_point {want.fix_point}"
                )
        inputs = [np.zeros(tuple(ins[0].dims), np.int8, order="C")]
        outputs = [np.zeros(tuple(t.dims), np.int8, order="C") for t in outs]
        return _Slot(runner, inputs, outputs, roles)

    def _describe(self, runner) -> Tuple[TensorInfo, Dict[str, TensorInfo]]:
        ins, outs = runner.get_input_tensors(), runner.get_output_tensors()
        by_role = {("semi" if int(t.dims[-1]) == SEMI_CHANNELS else "desc"): t for t in outs}
        return (
            self._tensor_info(ins[0], "input"),
            {role: self._tensor_info(by_role[role], role) for role in ("semi", "desc")},
        )

    def run(self, x: np.ndarray) -> Dict[str, np.ndarray]:
        """{"semi", "desc"} int8 NHWC for the int8 image x [1, H, W, 1]; safe to call from threads."""
        check_input(x, self.input, self.fixed_size)
        slot = self._slots.get()
        try:
            np.copyto(slot.inputs[0], x)
            job = slot.runner.execute_async(slot.inputs, slot.outputs)  # the edge runner: always (1, 0)
            if job[1] != 0:
                raise BackendError(f"the DPU runner returned status {job[1]} for job {job[0]}")
            slot.runner.wait(job)
            out = {role: buf.copy() for role, buf in zip(slot.roles, slot.outputs)}
        finally:
            self._slots.put(slot)
        return out
