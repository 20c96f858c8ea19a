"""The backend contract's constants and the one table of the network's shape constants, placements and detection
defaults.

A backend (``Backend``) runs the network and returns its raw heads, NHWC: ``semi`` [1, H/8, W/8, 65] (64 positions
of an 8x8 cell and a dustbin) and ``desc`` [1, H/8, W/8, 256]; int8 with fix points on the DPU and in its
emulation, float32 elsewhere. Where the model carries its own softmax (the xmodel's CPU subgraph, the model-zoo
recipe of the QDQ model) the backend hands it over as data (``softmax``), and the caller decides per call where and
how the softmax runs: that is the placement, a post-processing choice, not a property of the backend. The
``Backend`` protocol itself is in runtime/backends.py (typing.Protocol needs Python 3.8; this module also loads in
the Vitis AI docker's Python 3.7).
"""

from dataclasses import dataclass
from typing import Optional

from .errors import ConfigError
from .fixed_point import ModelSoftmax

CELL = 8  # the network's output stride: one semi/desc cell per 8x8 pixels
DUSTBIN = CELL * CELL  # index of the "no point here" channel of a cell
SEMI_CHANNELS = CELL * CELL + 1
DESC_CHANNELS = 256

BACKENDS = ("torch", "onnx", "int8", "dpu")
BACKEND_HELP = {
    "torch": "FP32 PyTorch",
    "onnx": "FP32 ONNX in onnxruntime",
    "int8": "the INT8 QDQ model in the DPU emulation (onnxruntime)",
    "dpu": "a compiled xmodel on the board's DPU through pynq_dpu (on a board only)",
}

# Where and how the cell softmax runs. The KV260's DPU has no softmax engine: the model's own int8 softmax (the
# CPU subgraph fix2float -> softmax -> float2fix of a model-zoo xmodel) runs on the PS too, so it is named for
# what it computes. "dpu" is the name earlier releases and the paper used; it stays accepted.
PLACEMENTS = ("ps", "ps-sparse", "ps-int8")
PLACEMENT_HELP = {
    "ps": "float32 softmax of every cell on the PS",
    "ps-sparse": "the same softmax, only of the cells that can reach the threshold (identical output)",
    "ps-int8": "the model's own int8 softmax recipe (xmodel CPU subgraph, fix point 7 out), on the PS",
    "auto": "time the first frames of a stream and take the fastest placement that keeps ps's matches",
}
PLACEMENT_ALIASES = {"dpu": "ps-int8"}
PLACEMENT_CHOICES = PLACEMENTS + ("auto",) + tuple(PLACEMENT_ALIASES)

DEFAULT_THRESHOLD = 0.015  # the original SuperPoint demo's detection threshold
DEFAULT_NMS_RADIUS = 4
DEFAULT_BORDER = 4
DEFAULT_MAX_KEYPOINTS = 1000


def placement_name(name: str) -> str:
    """The canonical placement for a name or alias; ConfigError naming the choices otherwise."""
    name = PLACEMENT_ALIASES.get(name, name)
    if name not in PLACEMENTS + ("auto",):
        raise ConfigError(f"softmax placement must be one of {PLACEMENT_CHOICES}, got {name!r}")
    return name


@dataclass(frozen=True)
class PostprocessConfig:
    """Detection parameters (the original SuperPoint demo's, top-k 1000) and the softmax placement."""

    softmax: str = "ps"
    threshold: float = DEFAULT_THRESHOLD
    nms_radius: int = DEFAULT_NMS_RADIUS
    border: int = DEFAULT_BORDER
    max_keypoints: Optional[int] = DEFAULT_MAX_KEYPOINTS

    def __post_init__(self):
        object.__setattr__(self, "softmax", placement_name(self.softmax))
        if not 0.0 < self.threshold < 1.0:
            raise ConfigError(f"the detection threshold must lie in (0, 1), got {self.threshold}")
        if self.nms_radius < 0 or self.border < 0:
            raise ConfigError(f"nms_radius and border must be >= 0, got {self.nms_radius}, {self.border}")
        if self.max_keypoints is not None and self.max_keypoints < 0:
            raise ConfigError(f"max_keypoints must be >= 0 or None, got {self.max_keypoints}")


SoftmaxRecipe = ModelSoftmax  # the model's own softmax on int8 semi codes, as data (core/fixed_point.py)
