"""Cell softmax on the PS: dense (``ps``) or restricted to cells that can reach the threshold (``ps-sparse``).

For a cell with logits l (64 positions + dustbin d), every probability satisfies
p_k = e^l_k / sum e^l <= e^l_k / (e^l_d + e^l_k) = 1 / (1 + e^(l_d - l_k)),
so p_k >= t is only possible if l_k - l_d >= log(t / (1 - t)). Cells failing that test for
their best position are skipped; every other cell gets exactly the dense computation, so
both placements give identical keypoints and scores. On int8 logits the test runs in
integer arithmetic: max_k q_k - q_d >= ceil(log(t / (1 - t)) * 2**fix_point).

The logits are handled channel-major ([65, cells]): reductions over the 65 channels are
then element-wise passes over contiguous rows, far faster than reducing 65-long rows, and
the arithmetic of each cell does not depend on which other cells are computed with it.
"""

import math
from typing import Optional, Tuple

import cv2
import numpy as np

from ..core.contract import DUSTBIN
from ..core.errors import ConfigError

# Slack that keeps the skip test conservative against float rounding in the softmax itself.
_LOGIT_SLACK = 1e-4
# exp(x) of float32 stays finite (and 65 of them summed) for |x| up to here.
_EXP_SAFE = 80.0


def logit_margin(threshold: float) -> float:
    """log(t / (1 - t)): the least l_k - l_dustbin with which p_k can reach t."""
    if not 0.0 < threshold < 1.0:
        raise ConfigError(f"the detection threshold must lie in (0, 1), got {threshold}")
    return math.log(threshold / (1.0 - threshold))


def channel_major(semi: np.ndarray) -> np.ndarray:
    """[cells, 65] (NHWC flattened) -> C-contiguous [65, cells], same dtype."""
    if semi.dtype in (np.int8, np.float32) and semi.shape[0] < 32768:
        return cv2.transpose(np.ascontiguousarray(semi))
    return np.ascontiguousarray(semi.T)


def softmax_columns(logits: np.ndarray, shift: bool = True) -> np.ndarray:
    """In-place softmax over axis 0 of a C-contiguous float32 [65, K] array; returns the 64 point rows.

    C order matters: numpy then reduces over axis 0 row by row, so each cell's result does
    not depend on the other columns (another memory order changes the summation order).
    ``shift=False`` skips subtracting each cell's maximum, which is safe when no logit can
    overflow exp (see ``needs_shift``) and saves a pass.
    """
    if not logits.flags.c_contiguous:
        raise ValueError("softmax_columns needs a C-contiguous array")
    if shift:
        logits -= logits.max(axis=0)
    exps = cv2.exp(logits, logits)  # element-wise like np.exp (same value for a cell wherever it sits), 2x faster
    if exps.shape[1] == 1:
        # One column is contiguous along axis 0, where numpy's sum goes pairwise; accumulate keeps row by row.
        total = np.add.accumulate(exps, axis=0)[-1]
    else:
        total = exps.sum(axis=0)
    points = exps[:DUSTBIN]
    points *= np.float32(1.0) / total
    return points


def needs_shift(best: np.ndarray, dustbin: np.ndarray, fix_point: Optional[int]) -> bool:
    """Whether exp could overflow (or a whole cell underflow) in float32 without the max shift.

    Decided from each cell's largest logit (max of its best position and its dustbin) over the
    whole map, so that dense and sparse computations of a cell are the same arithmetic.
    """
    scale = 1.0 if fix_point is None else 2.0**-fix_point
    if best.dtype == np.int8:
        return 128.0 * scale > _EXP_SAFE
    cell_max = np.maximum(best, dustbin)
    return not (float(cell_max.max()) * scale <= _EXP_SAFE and float(cell_max.min()) * scale >= -_EXP_SAFE)


def survivors(best: np.ndarray, dustbin: np.ndarray, fix_point: Optional[int], threshold: float) -> np.ndarray:
    """Indices of the cells whose best position (``best``) can reach ``threshold`` against their ``dustbin``."""
    margin = logit_margin(threshold)
    if best.dtype == np.int8:
        bound = math.ceil(margin * 2.0**fix_point - 1e-6)
        return np.flatnonzero(best.astype(np.int16) - dustbin.astype(np.int16) >= bound)
    scale = 1.0 if fix_point is None else 2.0**-fix_point
    return np.flatnonzero((best - dustbin) * np.float32(scale) >= np.float32(margin - _LOGIT_SLACK))


def surviving_cells(logits: np.ndarray, fix_point: Optional[int], threshold: float) -> np.ndarray:
    """Indices of the cells of channel-major logits [65, K] (int8 or float) that can reach threshold."""
    return survivors(logits[:DUSTBIN].max(axis=0), logits[DUSTBIN], fix_point, threshold)


def to_float(logits: np.ndarray, fix_point: Optional[int], owned: bool) -> np.ndarray:
    """float32 logits, dequantised with the fix point, that the softmax may overwrite (``owned``: ``logits`` is
    the caller's own copy, which a float32 input then is)."""
    out = logits if owned and logits.dtype == np.float32 else logits.astype(np.float32)
    if fix_point is not None:
        out *= np.float32(2.0**-fix_point)
    return out


def cell_probabilities(
    semi: np.ndarray, fix_point: Optional[int], threshold: float, sparse: bool
) -> Tuple[np.ndarray, np.ndarray]:
    """(cells, probs [64, K]): cell indices into the flattened H/8 x W/8 grid and their probabilities.

    ``semi`` is [cells, 65] (int8 with ``fix_point``, or float); dense mode returns every cell,
    sparse mode only the cells that can hold a point >= threshold.
    """
    logits = channel_major(semi)
    best, dustbin = logits[:DUSTBIN].max(axis=0), logits[DUSTBIN]
    shift = needs_shift(best, dustbin, fix_point)
    if sparse:
        cells = survivors(best, dustbin, fix_point, threshold)
        # gather whole NHWC rows (contiguous) and transpose them, instead of a strided column gather
        rows = to_float(channel_major(semi[cells]), fix_point, owned=True)
        return cells, softmax_columns(rows, shift)
    owned = not np.shares_memory(logits, semi)
    return np.arange(logits.shape[1]), softmax_columns(to_float(logits, fix_point, owned), shift)


def model_probabilities(semi: np.ndarray, recipe) -> Tuple[np.ndarray, np.ndarray]:
    """(cells, probs [K, 65] float32, NHWC rows) of placement ps-int8: the model's own softmax recipe on NHWC int8
    ``semi`` [1, Hc, Wc, 65], scaled by its output fix point."""
    prob = recipe(semi)[0]
    probs = prob.reshape(-1, prob.shape[-1]).astype(np.float32)
    if recipe.fix_point_out is not None:
        probs *= np.float32(2.0**-recipe.fix_point_out)
    return np.arange(probs.shape[0]), probs
