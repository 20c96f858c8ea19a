"""superpoint-dpu: SuperPoint from PyTorch to the KV260 DPU, with a PC emulation of the board.

The public API is imported lazily (PEP 562) so that ``import superpoint_dpu.models`` in the
Vitis AI docker, or ``superpoint_dpu.runtime`` on the board, pulls in nothing it does not need.
"""
import importlib

__version__ = "0.1.0"

_API = {
    "SuperPoint": "runtime.pipeline",
    "Features": "runtime.pipeline",
    "preprocess": "runtime.preprocess",
    "read_image": "runtime.io",
    "match_descriptors": "evaluation.matching",
    "SuperPointDpuError": "runtime.errors",
    "ImageError": "runtime.errors",
    "WeightsError": "runtime.errors",
    "ModelError": "runtime.errors",
    "BackendError": "runtime.errors",
    "XModelError": "runtime.errors",
}
__all__ = sorted(_API) + ["__version__"]


def __getattr__(name):
    if name in _API:
        return getattr(importlib.import_module("." + _API[name], __name__), name)
    raise AttributeError("module {!r} has no attribute {!r}".format(__name__, name))
