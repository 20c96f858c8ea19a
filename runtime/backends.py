"""Backends: run the network and return its raw heads in the NHWC backend contract (core/contract.py).

Float backends take float32 in [0, 1]; int8 backends (the DPU and its emulation) take the image quantised with
the input fix point. The post-processing never needs to know which backend produced the tensors.

torch and onnxruntime are imported inside the functions that need them.
"""

from pathlib import Path
from typing import Dict, Optional, Protocol, Tuple, runtime_checkable

import numpy as np

from ..core.contract import BACKENDS, CELL, DESC_CHANNELS, SEMI_CHANNELS, SoftmaxRecipe
from ..core.errors import BackendError, ModelError, require
from ..core.tensors import TensorInfo, nchw_to_nhwc


@runtime_checkable
class Backend(Protocol):
    """What the pipeline needs of a backend.

    ``input``: NHWC [1, H, W, 1] float32 in [0, 1], or int8 with its fix point. ``outputs``: {"semi", "desc"}
    TensorInfo. ``fixed_size``: (H, W), or None when any multiple of 8 works. ``softmax``: the model's own softmax
    on the ``semi`` codes (placement ps-int8), or None where the model has none. ``run(x)``: the raw heads.
    """

    name: str
    input: TensorInfo
    outputs: Dict[str, TensorInfo]
    fixed_size: Optional[Tuple[int, int]]
    softmax: Optional[SoftmaxRecipe]

    def run(self, x: np.ndarray) -> Dict[str, np.ndarray]: ...


def _float_outputs() -> Dict[str, TensorInfo]:
    return {
        "semi": TensorInfo("semi", (1, -1, -1, SEMI_CHANNELS), "float32"),
        "desc": TensorInfo("desc", (1, -1, -1, DESC_CHANNELS), "float32"),
    }


def check_input(x: np.ndarray, info: TensorInfo, fixed_size: Optional[Tuple[int, int]]) -> None:
    """BackendError unless x is NHWC [1, H, W, 1] of the backend's dtype (and size, if fixed)."""
    if x.dtype != np.dtype(info.dtype) or x.ndim != 4 or x.shape[0] != 1 or x.shape[3] != 1:
        raise BackendError(f"input must be {info.dtype} NHWC [1, H, W, 1], got {x.dtype} {x.shape}")
    if x.shape[1] % CELL or x.shape[2] % CELL:
        raise BackendError(f"input height and width must be multiples of {CELL}, got {x.shape[1]}x{x.shape[2]}")
    if fixed_size is not None and tuple(x.shape[1:3]) != tuple(fixed_size):
        raise BackendError(f"this model takes {fixed_size[0]}x{fixed_size[1]} (HxW), got {x.shape[1]}x{x.shape[2]}")


class TorchBackend:
    """FP32 PyTorch on the CPU (or a CUDA device), any input size that is a multiple of 8."""

    name = "torch"
    fixed_size = None
    softmax = None

    def __init__(self, weights=None, network=None, device: str = "cpu"):
        torch = require("torch", "host")
        if network is None:
            from ..models.weights import load_superpoint

            network, self.weights = load_superpoint(weights)
        else:
            self.weights = None
        self.device = torch.device(device)
        self.network = network.to(self.device).eval()
        self.input = TensorInfo("image", (1, -1, -1, 1), "float32")
        self.outputs = _float_outputs()

    def run(self, x: np.ndarray) -> Dict[str, np.ndarray]:
        import torch

        check_input(x, self.input, None)
        image = torch.from_numpy(np.ascontiguousarray(x).reshape(1, 1, x.shape[1], x.shape[2]))
        with torch.no_grad():
            semi, desc = self.network(image.to(self.device))
        return {"semi": nchw_to_nhwc(semi.cpu().numpy()), "desc": nchw_to_nhwc(desc.cpu().numpy())}


def default_threads() -> int:
    """All the cores this process may use."""
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def onnx_session(path: Path, threads: Optional[int]):
    ort = require("onnxruntime", "host")
    if not path.is_file():
        raise ModelError(f"ONNX model {path} does not exist; create one with `superpoint-dpu export`")
    options = ort.SessionOptions()
    options.log_severity_level = 3  # errors only: QDQ models make it list every folded initializer
    if threads:
        options.intra_op_num_threads = threads
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise ModelError(f"{path} is not an ONNX model onnxruntime can load: {str(exc).splitlines()[0]}") from exc


def describe_onnx_model(session, path) -> Tuple[Tuple[int, int], Dict[str, str]]:
    """((H, W), {role: output name}) of a SuperPoint raw-head ONNX model; ModelError otherwise."""
    inputs, outputs = session.get_inputs(), session.get_outputs()
    shape = list(inputs[0].shape) if len(inputs) == 1 else []
    if len(shape) != 4 or shape[:2] != [1, 1] or not all(isinstance(d, int) for d in shape):
        got = [(i.name, i.shape) for i in inputs]
        raise ModelError(
            f"{path} is not a SuperPoint raw-head model: expected one input [1, 1, H, W] with "
            f"fixed H, W, got {got}; export one with `superpoint-dpu export`"
        )
    height, width = shape[2], shape[3]
    roles = {}
    for out in outputs:
        s = list(out.shape)
        if len(s) == 4 and s[2:] == [height // CELL, width // CELL] and s[1] in (SEMI_CHANNELS, DESC_CHANNELS):
            roles["semi" if s[1] == SEMI_CHANNELS else "desc"] = out.name
    if len(outputs) != 2 or len(roles) != 2:
        got = [(o.name, o.shape) for o in outputs]
        raise ModelError(
            f"{path} is not a SuperPoint raw-head model: expected two outputs with 65 and 256 "
            f"channels at {height // CELL}x{width // CELL}, got {got}"
        )
    return (height, width), roles


class OnnxBackend:
    """FP32 ONNX model in onnxruntime.

    With ``model`` it runs that file (fixed size). Without, it exports the selected weights
    for each new input size into the cache folder and runs those (any multiple of 8).
    """

    name = "onnx"
    softmax = None

    def __init__(self, model=None, weights=None, threads: Optional[int] = None):
        self.threads = threads
        self.input = TensorInfo("image", (1, -1, -1, 1), "float32")
        self.outputs = _float_outputs()
        self._weights = weights
        self._sessions = {}
        self.model_path = None
        self.fixed_size = None
        if model is not None:
            self.model_path = Path(model)
            session = onnx_session(self.model_path, threads)
            size, roles = describe_onnx_model(session, self.model_path)
            self._sessions[size] = (session, roles)
            self.fixed_size = size
            self.input = TensorInfo(session.get_inputs()[0].name, (1, size[0], size[1], 1), "float32")

    def _session_for(self, size: Tuple[int, int]):
        if size not in self._sessions:
            if self.fixed_size is not None:
                raise BackendError(
                    f"{self.model_path} takes {self.fixed_size[0]}x{self.fixed_size[1]} (HxW), "
                    f"got {size[0]}x{size[1]}; export a model of that size"
                )
            from ..models.export import cached_onnx_export

            path = cached_onnx_export(self._weights, *size)
            session = onnx_session(path, self.threads)
            self._sessions[size] = (session, describe_onnx_model(session, path)[1])
        return self._sessions[size]

    def run(self, x: np.ndarray) -> Dict[str, np.ndarray]:
        check_input(x, self.input, self.fixed_size)
        session, roles = self._session_for((x.shape[1], x.shape[2]))
        feed = {session.get_inputs()[0].name: x.reshape(1, 1, x.shape[1], x.shape[2])}
        names = [roles["semi"], roles["desc"]]
        semi, desc = session.run(names, feed)
        return {"semi": nchw_to_nhwc(semi), "desc": nchw_to_nhwc(desc)}


def make_backend(name: str, weights=None, model=None):
    """A backend by name: "torch" (weights), "onnx" (model file, or weights exported on demand),
    "int8" (the INT8 QDQ model in the DPU emulation) or "dpu" (a compiled xmodel on the board's DPU)."""
    if name == "torch":
        if model is not None:
            raise BackendError("--model is for the onnx and int8 backends; the torch backend takes --weights")
        return TorchBackend(weights)
    if name == "onnx":
        return OnnxBackend(model=model, weights=weights)
    if name == "int8":
        if model is None:
            raise BackendError(
                "the int8 backend needs --model MODEL_int8.onnx (make one with `superpoint-dpu quantize`)"
            )
        from .emulation import EmulationBackend

        return EmulationBackend(model)
    if name == "dpu":
        if model is None:
            raise BackendError(
                "the dpu backend needs --model MODEL.xmodel, compiled for this board (`superpoint-dpu compile`)"
            )
        from .dpu import DpuBackend

        return DpuBackend(model)
    raise BackendError(f"unknown backend {name!r}; choose one of {BACKENDS}")
