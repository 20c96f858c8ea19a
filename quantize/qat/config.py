"""What and how to train (``QatConfig``), and what a run gives (``QatResult``)."""

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

from ...core.errors import ConfigError
from ..training_options import AMP_DTYPES, AMP_MODES, BIAS_FIX_POINTS, LR_SCHEDULES, OBJECTIVES
from .bits import parse_bits

__all__ = ["AMP_DTYPES", "AMP_MODES", "BIAS_FIX_POINTS", "LR_SCHEDULES", "OBJECTIVES", "QatConfig", "QatResult"]


@dataclass
class QatConfig:
    """What and how to train. ``size`` (H, W) multiples of 8; ``device`` "cpu" or "cuda"; ``amp`` one of
    ``AMP_MODES``."""

    bits: str = "8"
    steps: int = 200
    batch: int = 2
    size: Tuple[int, int] = (240, 320)  # what trains: the whole image, or a crop of an ``image_size`` image
    image_size: Optional[Tuple[int, int]] = None  # the size the images are loaded at (None: ``size``)
    lr: float = 1e-4
    fix_point_lr: float = 5e-3
    lr_schedule: str = "cosine"  # constant until 2026-12-21: cosine keeps more of FP32 (docs/HELD_OUT.md)
    objective: str = "labels"
    distill: float = 1.0  # "labels" only; re-checked on the held-out pairs (docs/HELD_OUT.md): 1 beats 4 on prec@3
    heatmap_weight: float = 1.0  # "fidelity" only: weight of the log-heatmap term around the threshold
    count_weight: float = 0.0  # "fidelity" only: weight of the per-image point-count term
    matching_weight: float = 0.0  # "fidelity" only: weight of the descriptor neighbour-distribution term
    descriptor_weight: float = 1.0
    bias_fix_points: str = "trained"  # or "unclipped": never finer than the finest that clips none of its values
    photometric: bool = False  # each view photometrically changed as in SuperPoint's training (qat/photometric.py)
    positive_margin: float = 1.0
    negative_margin: float = 0.2
    calibration_images: int = 4
    checkpoint_every: int = 25
    seed: int = 0
    device: str = "cpu"
    amp: str = "off"
    warp: Dict = field(
        default_factory=lambda: {"scale": 0.15, "rotation_deg": 15.0, "perspective": 0.08, "translation": 0.08}
    )

    def __post_init__(self):
        parse_bits(self.bits)
        self.size = tuple(int(v) for v in self.size)
        if self.size[0] % 8 or self.size[1] % 8 or min(self.size) < 32:
            raise ConfigError(f"the training size must be multiples of 8 and at least 32x32, got {self.size}")
        self.image_size = tuple(int(v) for v in (self.image_size or self.size))
        if self.image_size[0] % 8 or self.image_size[1] % 8 or any(a < b for a, b in zip(self.image_size, self.size)):
            raise ConfigError(
                f"the image size {self.image_size} must be multiples of 8 and at least the training size {self.size}"
            )
        if min(self.heatmap_weight, self.count_weight, self.matching_weight) < 0:
            weights = (self.heatmap_weight, self.count_weight, self.matching_weight)
            raise ConfigError(f"the heatmap, count and matching weights must be >= 0, got {weights}")
        if self.objective == "labels" and (self.count_weight or self.matching_weight):
            raise ConfigError(
                "the count and matching terms belong to the fidelity objective; add --objective fidelity, or leave "
                "--count-weight and --matching-weight at 0"
            )
        if self.steps < 0 or self.batch < 1:
            raise ConfigError(f"steps must be >= 0 and batch >= 1, got {self.steps}, {self.batch}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        if self.bias_fix_points not in BIAS_FIX_POINTS:
            raise ConfigError(
                f"bias_fix_points must be one of {', '.join(BIAS_FIX_POINTS)}, got {self.bias_fix_points!r}"
            )
        if self.objective not in OBJECTIVES:
            raise ConfigError(f"objective must be one of {', '.join(OBJECTIVES)}, got {self.objective!r}")
        if self.device not in ("cpu", "cuda"):
            raise ConfigError(f"device must be 'cpu' or 'cuda', got {self.device!r}")
        if self.amp not in AMP_MODES:
            raise ConfigError(f"amp must be one of {', '.join(AMP_MODES)}, got {self.amp!r}")


@dataclass
class QatResult:
    checkpoint: str
    steps: int
    seconds: float
    losses: List[Dict[str, float]]
    fix_points: Dict[str, int]
    shift_moves: List[str]  # each distinct fix-point move into the DPU's shift limits, or to hold a bias unclipped
    step_seconds: Optional[float] = None  # a step's seconds after this run's first (warm-up left out); None under 2
