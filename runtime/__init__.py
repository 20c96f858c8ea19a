"""Board-side runtime: pre/post-processing, backends, the SuperPoint pipeline.

Imports numpy and OpenCV only; backends import their heavy dependency inside functions.
Names are resolved lazily (PEP 562) so importing one submodule does not import the rest.
"""
import importlib

_API = {
    "SuperPoint": "pipeline",
    "Features": "pipeline",
    "TensorInfo": "tensors",
    "preprocess": "preprocess",
    "read_image": "io",
}
__all__ = sorted(_API)


def __getattr__(name):
    if name in _API:
        return getattr(importlib.import_module("." + _API[name], __name__), name)
    raise AttributeError("module {!r} has no attribute {!r}".format(__name__, name))
