"""Pick the backend for where the code runs: the DPU on a board with pynq_dpu, else the INT8 emulation.

The notebooks and the board scripts call ``choose_backend`` so that the same cell runs on a KV260 and on a PC;
``BackendChoice.reason`` says which backend was taken and why (a notebook's first output).

Board-side module: numpy only at import; the backends import what they need.
"""

import importlib.util
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, List, Optional, Tuple, Union

from ..core.errors import ConfigError, SuperPointDpuError
from ..core.pathlike import PathLike

XMODEL_ENV = "SUPERPOINT_DPU_XMODEL"  # the compiled xmodel on the board
INT8_ENV = "SUPERPOINT_DPU_INT8"  # an INT8 QDQ model for the emulation
DEFAULT_XMODEL = "superpoint_kv260.xmodel"


@dataclass
class BackendChoice:
    """The backend, its kind ("dpu" or "int8"), why it was chosen, and what it says about itself."""

    backend: object
    kind: str
    reason: str
    notes: List[str] = field(default_factory=list)

    @property
    def fixed_size(self) -> Tuple[int, int]:
        return tuple(self.backend.fixed_size)

    def __str__(self) -> str:
        return "\n".join([self.reason] + self.notes)


def board_present() -> Tuple[bool, str]:
    """(True, board) where pynq_dpu is importable and a supported board is detected; (False, why not) otherwise."""
    from ..overlays.boards import detect_board

    if importlib.util.find_spec("pynq_dpu") is None:
        return False, "pynq_dpu is not installed (it exists only on the board)"
    try:
        return True, detect_board().name
    except ConfigError as exc:
        return False, f"pynq_dpu is installed but no supported board was detected ({exc})"


def choose_backend(
    xmodel: Optional[PathLike] = None,
    int8_model: Union[None, PathLike, Callable[..., PathLike]] = None,
    size: Tuple[int, int] = (480, 640),
    weights=None,
    threads: int = 1,
) -> BackendChoice:
    """The DPU backend on a board (``xmodel``, else $SUPERPOINT_DPU_XMODEL, else ./superpoint_kv260.xmodel), else
    the INT8 emulation of ``int8_model`` given as a path, else of $SUPERPOINT_DPU_INT8, else of the path that
    ``int8_model`` given as a function ``(weights, height, width) -> path`` returns on a PC (e.g.
    ``superpoint_dpu.quantize.default_model.default_int8_model``: the shipped QAT model of the default weights,
    or the PTQ default recipe quantised once, cached). On the board every pre-check of DpuBackend applies."""
    on_board, what = board_present()
    if on_board:
        from .dpu import DpuBackend

        path = Path(xmodel or os.environ.get(XMODEL_ENV) or DEFAULT_XMODEL)
        if not path.is_file():
            raise ConfigError(
                f"on the {what} the DPU backend needs the compiled xmodel, and {path} does not exist: "
                f"copy the xmodel compiled for {what} there, or set ${XMODEL_ENV}"
            )
        backend = DpuBackend(path, board=what, threads=threads)
        return BackendChoice(
            backend, "dpu", f"backend: DPU on the {what} ({path.name}), through pynq_dpu", list(backend.notes)
        )
    from .emulation import EmulationBackend

    model = int8_model if int8_model is not None and not callable(int8_model) else None
    model = model or os.environ.get(INT8_ENV) or int8_model
    if model is None:
        raise ConfigError(
            f"not on a board ({what}) and no INT8 model for the emulation: set ${INT8_ENV}, or pass "
            "int8_model= a QDQ model made by `superpoint-dpu quantize` (or "
            "superpoint_dpu.quantize.default_model.default_int8_model, which finds or makes one)"
        )
    if callable(model):
        try:
            model = model(weights, *size)
        except SuperPointDpuError as exc:
            raise ConfigError(f"not on a board ({what}) and no INT8 model for the emulation: {exc}") from exc
    backend = EmulationBackend(model)
    h, w = backend.fixed_size
    return BackendChoice(
        backend,
        "int8",
        f"backend: INT8 DPU emulation in onnxruntime ({Path(model).name}, "
        f"{h}x{w}), because {what}; the same code uses the DPU on a board",
    )


def comparison_backends(choice: BackendChoice, weights=None) -> Tuple[dict, List[str]]:
    """({label: backend}, notes): the chosen INT8 backend, plus FP32 PyTorch where torch is installed (the PC;
    the board has no torch), for FP32-against-INT8 tables."""
    label = "INT8 DPU" if choice.kind == "dpu" else "INT8 emulation"
    backends, notes = {label: choice.backend}, []
    if importlib.util.find_spec("torch") is None:
        notes.append(
            "FP32 skipped: PyTorch is not installed here (on the board it never is); run this on a PC for the FP32 rows"
        )
        return backends, notes
    from .backends import TorchBackend

    backends = {"FP32 torch": TorchBackend(weights), **backends}
    return backends, notes
