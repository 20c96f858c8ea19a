"""The one post-processing, shared by every backend: raw heads -> keypoints, scores, descriptors.

softmax (placement ``ps``, ``ps-sparse``, or the model's own int8 recipe for ``ps-int8``) -> drop dustbin ->
depth-to-space (channel i*8+j of cell (m, n) -> pixel (8m+i, 8n+j)) -> threshold -> exact
greedy NMS -> border removal -> top-k -> bilinear descriptors.
"""

import time
from dataclasses import dataclass
from typing import Dict, Optional

import cv2
import numpy as np

from ..core.contract import CELL, DUSTBIN, PostprocessConfig, SoftmaxRecipe
from ..core.errors import BackendError, ConfigError
from .descriptors import sample_descriptors
from .nms import nms
from .softmax import cell_probabilities, channel_major


@dataclass
class Detections:
    """Keypoints (x, y) in network-input pixels, scores, descriptors, and stage times in seconds."""

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: Optional[np.ndarray]
    timings: Dict[str, float]
    cells_evaluated: float


def _point_probabilities(outputs, fix_points, config: PostprocessConfig, model_softmax: Optional[SoftmaxRecipe]):
    """(cells, probs [64, K]) from the backend outputs, according to the placement."""
    if config.softmax == "auto":
        raise ConfigError(
            "softmax placement 'auto' is chosen per stream (SuperPoint.stream); "
            "post-process one frame with ps, ps-sparse or ps-int8"
        )
    if config.softmax == "ps-int8":
        if model_softmax is None:
            raise BackendError(
                "softmax placement ps-int8 (alias dpu) runs the model's own int8 softmax, and this backend's model "
                "has none (a float model, or an xmodel without a softmax subgraph the PS can run). Use --softmax ps "
                "or ps-sparse, or the int8 or dpu backend."
            )
        prob = model_softmax(outputs["semi"])[0]
        probs = channel_major(prob.reshape(-1, prob.shape[-1]))[:DUSTBIN].astype(np.float32)
        if model_softmax.fix_point_out is not None:
            probs *= np.float32(2.0**-model_softmax.fix_point_out)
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


def postprocess(
    outputs: Dict[str, np.ndarray],
    fix_points: Dict[str, Optional[int]],
    config: PostprocessConfig,
    descriptors: bool = True,
    model_softmax: Optional[SoftmaxRecipe] = None,
) -> Detections:
    """Detections from NHWC backend outputs {"semi": [1,Hc,Wc,65], "desc": [1,Hc,Wc,256]}; ``model_softmax`` is
    the backend's own softmax recipe, which placement ps-int8 runs."""
    t0 = time.perf_counter()
    hc, wc = outputs["semi"].shape[1:3]
    height, width = hc * CELL, wc * CELL
    cells, probs = _point_probabilities(outputs, fix_points, config, model_softmax)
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
