"""superpoint-dpu: SuperPoint from PyTorch to the KV260 DPU, with a PC emulation of the board.

The public API is imported lazily (PEP 562) so that ``import superpoint_dpu.models`` in the
Vitis AI docker, or ``superpoint_dpu.runtime`` on the board, pulls in nothing it does not need.
"""

from .core.lazy import lazy_getattr

__version__ = "0.1.0"

_API = {
    "SuperPoint": "runtime.pipeline",
    "Features": "runtime.pipeline",
    "preprocess": "runtime.preprocess",
    "read_image": "core.io",
    "match_descriptors": "runtime.matching",
    "SuperPointDpuError": "core.errors",
    "ImageError": "core.errors",
    "WeightsError": "core.errors",
    "ModelError": "core.errors",
    "BackendError": "core.errors",
    "XModelError": "core.errors",
}
__all__ = sorted(_API) + ["__version__"]

__getattr__ = lazy_getattr(__name__, _API)
