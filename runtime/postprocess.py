"""The one post-processing, shared by every backend: raw heads -> keypoints, scores, descriptors.

softmax (placement ``ps``, ``ps-sparse``, or the model's own int8 recipe for ``ps-int8``) -> drop dustbin ->
depth-to-space (channel i*8+j of cell (m, n) -> pixel (8m+i, 8n+j)) -> threshold -> exact
greedy NMS -> border removal -> top-k -> bilinear descriptors. Where numba is installed the same stages run as
compiled kernels (runtime/compiled.py), with the same keypoints and scores.
"""

import time
from dataclasses import dataclass
from typing import Dict, Optional

import cv2
import numpy as np

from ..core.contract import CELL, DUSTBIN, PostprocessConfig, SoftmaxRecipe
from ..core.errors import BackendError, ConfigError
from .compiled import compiled_descriptors, compiled_detect, kernels
from .descriptors import sample_descriptors
from .nms import nms
from .softmax import cell_probabilities, channel_major, model_probabilities


@dataclass
class Detections:
    """Keypoints (x, y) in network-input pixels, scores, descriptors, and stage times in seconds."""

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: Optional[np.ndarray]
    timings: Dict[str, float]
    cells_evaluated: float


def _check_placement(config: PostprocessConfig, model_softmax: Optional[SoftmaxRecipe]):
    if config.softmax == "auto":
        raise ConfigError(
            "softmax placement 'auto' is chosen per stream (SuperPoint.stream); "
            "post-process one frame with ps, ps-sparse or ps-int8"
        )
    if config.softmax == "ps-int8" and model_softmax is None:
        raise BackendError(
            "softmax placement ps-int8 (alias dpu) runs the model's own int8 softmax, and this backend's model "
            "has none (a float model, or an xmodel without a softmax subgraph the PS can run). Use --softmax ps "
            "or ps-sparse, or the int8 or dpu backend."
        )


def _point_probabilities(outputs, fix_points, config: PostprocessConfig, model_softmax: Optional[SoftmaxRecipe]):
    """(cells, probs [64, K]) from the backend outputs, according to the placement."""
    if config.softmax == "ps-int8":
        cells, probs = model_probabilities(outputs["semi"], model_softmax)
        return cells, channel_major(probs)[:DUSTBIN]
    semi = outputs["semi"][0]
    flat = semi.reshape(-1, semi.shape[-1])
    return cell_probabilities(flat, fix_points.get("semi"), config.threshold, config.softmax == "ps-sparse")


def _detect(outputs, fix_points, config: PostprocessConfig, model_softmax, height: int, width: int):
    """(keypoints [N, 2] float32, scores [N] float32, cells evaluated, seconds of the softmax) with numpy and
    OpenCV."""
    t0 = time.perf_counter()
    cells, probs = _point_probabilities(outputs, fix_points, config, model_softmax)
    softmax_seconds = time.perf_counter() - t0
    ys, xs, scores = candidates(cells, probs, config.threshold, width // CELL)
    keep = nms(ys, xs, scores, (height, width), config.nms_radius)
    b = config.border
    inside = (xs[keep] >= b) & (xs[keep] < width - b) & (ys[keep] >= b) & (ys[keep] < height - b)
    keep = keep[inside][: config.max_keypoints]
    keypoints = np.stack([xs[keep], ys[keep]], axis=1).astype(np.float32).reshape(-1, 2)
    return keypoints, scores[keep].astype(np.float32), len(cells), softmax_seconds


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
    compiled: Optional[bool] = None,
) -> Detections:
    """Detections from NHWC backend outputs {"semi": [1,Hc,Wc,65], "desc": [1,Hc,Wc,256]}; ``model_softmax`` is
    the backend's own softmax recipe, which placement ps-int8 runs.

    ``compiled``: None runs the compiled kernels where numba is installed (runtime/compiled.py), else numpy and
    OpenCV; False always the numpy path; True the kernels or a BackendError. Both give the same keypoints and
    scores.
    """
    _check_placement(config, model_softmax)
    t0 = time.perf_counter()
    hc, wc = outputs["semi"].shape[1:3]
    height, width = hc * CELL, wc * CELL
    jit = kernels() if compiled is not False else None
    if compiled and jit is None:
        raise BackendError(
            "the compiled post-processing needs numba (pip install 'superpoint-dpu[fast]'), and numba is not "
            "importable here (or SUPERPOINT_DPU_JIT=0 is set); run without compiled=True for the numpy path"
        )
    if jit is None:
        keypoints, scores, cells, softmax_seconds = _detect(outputs, fix_points, config, model_softmax, height, width)
    else:
        keypoints, scores, cells, softmax_seconds = compiled_detect(jit, outputs, fix_points, config, model_softmax)
    t2 = time.perf_counter()
    if not descriptors:
        desc = None
    elif jit is None:
        desc = sample_descriptors(outputs["desc"][0], keypoints)
    else:
        desc = compiled_descriptors(jit, outputs["desc"][0], keypoints)
    t3 = time.perf_counter()
    timings = {"softmax": softmax_seconds, "nms": t2 - t0 - softmax_seconds, "descriptors": t3 - t2}
    return Detections(keypoints, scores, desc, timings, cells / float(hc * wc))
