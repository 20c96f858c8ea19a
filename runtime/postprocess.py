"""The one post-processing, shared by every backend: raw heads -> keypoints, scores, descriptors.

softmax (placement ``ps``, ``ps-sparse``, or the model's own for ``dpu``) -> drop dustbin ->
depth-to-space (channel i*8+j of cell (m, n) -> pixel (8m+i, 8n+j)) -> threshold -> exact
greedy NMS -> border removal -> top-k -> bilinear descriptors.
"""
import time
from dataclasses import dataclass
from typing import Dict, Optional

import cv2
import numpy as np

from .descriptors import sample_descriptors
from .errors import BackendError, ConfigError
from .nms import nms
from .softmax import DUSTBIN, cell_probabilities, channel_major

CELL = 8
PLACEMENTS = ("ps", "ps-sparse", "dpu")


@dataclass(frozen=True)
class PostprocessConfig:
    """Detection parameters (defaults of the original SuperPoint demo, top-k 1000)."""

    softmax: str = "ps"
    threshold: float = 0.015
    nms_radius: int = 4
    border: int = 4
    max_keypoints: Optional[int] = 1000

    def __post_init__(self):
        if self.softmax not in PLACEMENTS:
            raise ConfigError(f"softmax placement must be one of {PLACEMENTS}, got {self.softmax!r}")
        if not 0.0 < self.threshold < 1.0:
            raise ConfigError(f"the detection threshold must lie in (0, 1), got {self.threshold}")
        if self.nms_radius < 0 or self.border < 0:
            raise ConfigError(f"nms_radius and border must be >= 0, got {self.nms_radius}, {self.border}")
        if self.max_keypoints is not None and self.max_keypoints < 0:
            raise ConfigError(f"max_keypoints must be >= 0 or None, got {self.max_keypoints}")


@dataclass
class Detections:
    """Keypoints (x, y) in network-input pixels, scores, descriptors, and stage times in seconds."""

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: Optional[np.ndarray]
    timings: Dict[str, float]
    cells_evaluated: float


def _point_probabilities(outputs, fix_points, config: PostprocessConfig):
    """(cells, probs [64, K]) from the backend outputs, according to the placement."""
    if config.softmax == "dpu":
        if "prob" not in outputs:
            raise BackendError(
                "softmax placement 'dpu' needs a backend whose model computes the softmax itself "
                "(output 'prob'); this backend only provides raw logits. Use --softmax ps or ps-sparse, "
                "or a model compiled with its softmax."
            )
        prob = outputs["prob"][0]
        probs = channel_major(prob.reshape(-1, prob.shape[-1]))[:DUSTBIN].astype(np.float32)
        if fix_points.get("prob") is not None:
            probs *= np.float32(2.0 ** -fix_points["prob"])
        return np.arange(probs.shape[1]), probs
    semi = outputs["semi"][0]
    flat = semi.reshape(-1, semi.shape[-1])
    return cell_probabilities(flat, fix_points.get("semi"), config.threshold, config.softmax == "ps-sparse")


def candidates(cells: np.ndarray, probs: np.ndarray, threshold: float, map_width: int):
    """(ys, xs, scores) of all points >= threshold; depth-to-space done on the indices only."""
    above = np.ascontiguousarray(probs >= np.float32(threshold)).view(np.uint8)
    found = cv2.findNonZero(above) if above.size else None
    if found is None:
        empty = np.zeros(0, np.int64)
        return empty, empty, np.zeros(0, np.float32)
    found = found.reshape(-1, 2)
    cols, channels = found[:, 0].astype(np.int64), found[:, 1].astype(np.int64)
    scores = probs[channels, cols]
    cell_y, cell_x = np.divmod(cells[cols], map_width)
    return cell_y * CELL + channels // CELL, cell_x * CELL + channels % CELL, scores


def postprocess(outputs: Dict[str, np.ndarray], fix_points: Dict[str, Optional[int]],
                config: PostprocessConfig, descriptors: bool = True) -> Detections:
    """Detections from NHWC backend outputs {"semi": [1,Hc,Wc,65], "desc": [1,Hc,Wc,256]}."""
    t0 = time.perf_counter()
    hc, wc = outputs["semi"].shape[1:3] if "semi" in outputs else outputs["prob"].shape[1:3]
    height, width = hc * CELL, wc * CELL
    cells, probs = _point_probabilities(outputs, fix_points, config)
    t1 = time.perf_counter()
    ys, xs, scores = candidates(cells, probs, config.threshold, wc)
    keep = nms(ys, xs, scores, (height, width), config.nms_radius)
    b = config.border
    inside = (xs[keep] >= b) & (xs[keep] < width - b) & (ys[keep] >= b) & (ys[keep] < height - b)
    keep = keep[inside][: config.max_keypoints]
    keypoints = np.stack([xs[keep], ys[keep]], axis=1).astype(np.float32)
    scores = scores[keep].astype(np.float32)
    t2 = time.perf_counter()
    desc = sample_descriptors(outputs["desc"][0], keypoints) if descriptors else None
    t3 = time.perf_counter()
    timings = {"softmax": t1 - t0, "nms": t2 - t1, "descriptors": t3 - t2}
    return Detections(keypoints.reshape(-1, 2), scores, desc, timings, len(cells) / float(hc * wc))
