"""Board-side runtime: pre/post-processing, backends, the SuperPoint pipeline.

Imports numpy and OpenCV only; backends import their heavy dependency inside functions.
Names are resolved lazily (PEP 562) so importing one submodule does not import the rest.
"""

from ..core.lazy import lazy_getattr

_API = {
    "SuperPoint": "pipeline",
    "Features": "pipeline",
    "TensorInfo": ".core.tensors",
    "preprocess": "preprocess",
    "read_image": ".core.io",
}
__all__ = sorted(_API)

__getattr__ = lazy_getattr(__name__, _API)
