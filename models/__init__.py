"""SuperPoint network, weight formats and ONNX export (host side; imports torch)."""

from .superpoint import LAYOUTS, MagicLeapSuperPoint, OpenSuperPoint, build_network
from .weights import WeightsInfo, default_weights_path, load_superpoint, network_from_state_dict, resolve_weights

__all__ = [
    "LAYOUTS",
    "MagicLeapSuperPoint",
    "OpenSuperPoint",
    "build_network",
    "WeightsInfo",
    "default_weights_path",
    "load_superpoint",
    "network_from_state_dict",
    "resolve_weights",
]
