"""Board side: the supported boards, their DPU overlays and fingerprints, and loading the overlay via pynq_dpu.

Names are resolved lazily (PEP 562); importing this package imports only the standard library.
"""

from ..core.lazy import lazy_getattr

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

__getattr__ = lazy_getattr(__name__, _API)
