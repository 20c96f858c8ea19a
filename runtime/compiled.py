"""The post-processing through the compiled kernels of ``runtime/kernels.py``, where numba is installed.

Same stages, same results as ``postprocess._detect`` and ``descriptors.sample_descriptors`` (keypoints and scores
bit-identical, descriptors to float32 rounding; tests/test_compiled.py), 2.3-4x faster at 480x640
(docs/POSTPROCESSING.md): each kernel is one pass over its data where numpy needs a call, and a pass over memory,
per operation. The small decisions (whether the softmax needs its max shift, which cells can reach the threshold)
and OpenCV's exp stay shared with the numpy path. Board code imports numba only here, inside ``kernels()``.
"""

import os
import time
from typing import Optional

import cv2
import numpy as np

from ..core.contract import CELL, PostprocessConfig
from .softmax import model_probabilities, needs_shift, survivors, to_float

_LOADED = {}


def kernels():
    """The compiled kernels (module ``runtime.kernels``), or None where numba is missing or fails to import, or
    where ``SUPERPOINT_DPU_JIT=0`` asks for the numpy path."""
    if os.environ.get("SUPERPOINT_DPU_JIT", "1") == "0":
        return None
    if "kernels" not in _LOADED:
        try:
            from . import kernels as module
        except ImportError:
            module = None
        _LOADED["kernels"] = module
    return _LOADED["kernels"]


def _exponentials(jit, semi: np.ndarray, fix_point: Optional[int], threshold: float, sparse: bool):
    """(cells, exponentials [S, 65], NHWC rows): ``softmax.cell_probabilities``' arithmetic before the
    normalisation (which ``point_keys`` does on the fly), without transposing the map (exp is element-wise)."""
    flat = semi.reshape(-1, semi.shape[-1])
    best, dustbin = jit.cell_maxima(flat)
    shift = needs_shift(best, dustbin, fix_point)
    if sparse:
        cells = survivors(best, dustbin, fix_point, threshold)
        rows = flat[cells]
    else:
        cells, rows = np.arange(flat.shape[0]), flat
    if not rows.size:
        return cells, np.zeros(rows.shape, np.float32)
    if fix_point is None and not shift and rows.dtype == np.float32 and not sparse:
        return cells, cv2.exp(rows)  # a new array: the backend's outputs stay untouched
    logits = to_float(rows, fix_point, owned=sparse)  # sparse rows are a gathered copy, dense ones the backend's
    if shift:
        logits -= logits.max(axis=1, keepdims=True)
    return cells, cv2.exp(logits, logits)


def compiled_detect(jit, outputs, fix_points, config: PostprocessConfig, model_softmax):
    """(keypoints [N, 2] float32, scores [N] float32, cells evaluated, seconds of the softmax)."""
    t0 = time.perf_counter()
    semi = outputs["semi"]
    hc, wc = semi.shape[1:3]
    if config.softmax == "ps-int8":
        cells, values = model_probabilities(semi, model_softmax)
    else:
        sparse = config.softmax == "ps-sparse"
        cells, values = _exponentials(jit, semi[0], fix_points.get("semi"), config.threshold, sparse)
    normalise = config.softmax != "ps-int8"
    keys, count = jit.point_keys(np.ascontiguousarray(values), cells, config.threshold, wc, normalise)
    softmax_seconds = time.perf_counter() - t0  # the normalisation happens in point_keys, with the threshold
    keys = np.sort(keys[:count])
    limit = -1 if config.max_keypoints is None else config.max_keypoints
    height, width = hc * CELL, wc * CELL
    kept = jit.greedy_nms(keys, height, width, config.nms_radius, config.border, limit)
    pixel = kept & 0xFFFFFFFF
    keypoints = np.stack([pixel % width, pixel // width], axis=1).astype(np.float32).reshape(-1, 2)
    scores = (0x7FFFFFFF - (kept >> 32)).astype(np.int32).view(np.float32)
    return keypoints, scores, len(cells), softmax_seconds


def compiled_descriptors(jit, coarse: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """[N, C] float32 unit descriptors, as ``descriptors.sample_descriptors``."""
    if len(keypoints) == 0:
        return np.zeros((0, coarse.shape[-1]), np.float32)
    return jit.bilinear_descriptors(np.ascontiguousarray(coarse), np.ascontiguousarray(keypoints, np.float32))
