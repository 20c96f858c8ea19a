"""Board side: the supported boards, their DPU overlays and fingerprints, and loading the overlay via pynq_dpu.

Names are resolved lazily (PEP 562); importing this package imports only the standard library.
"""
import importlib

_API = {
    "BOARDS": "boards",
    "BoardOverlay": "boards",
    "OverlayFiles": "boards",
    "get_board": "boards",
    "detect_board": "boards",
    "locate_overlay": "boards",
    "load_overlay": "boards",
    "pynq_dpu_xclbin": "boards",
    "manifest": "boards",
}
__all__ = sorted(_API)


def __getattr__(name):
    if name in _API:
        return getattr(importlib.import_module("." + _API[name], __name__), name)
    raise AttributeError("module {!r} has no attribute {!r}".format(__name__, name))
