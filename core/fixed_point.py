"""DPU fixed-point arithmetic on the host: quantise / dequantise with power-of-two scales, and the
CPU-subgraph ops of compiled models (fix2float -> softmax -> float2fix) run exactly on the PS.

real = q * 2**-fix_point, q int8 in [-128, 127]. Rounding modes as in XIR:
"DPU_ROUND" (activations, the network input): floor(x + 0.5), ties up;
"STD_ROUND" (weights, bias): std::round, ties away from zero;
"PY3_ROUND": ties to even (what onnxruntime's QuantizeLinear does).
"""

from dataclasses import dataclass
from typing import Iterable, Optional, Sequence, Union

import numpy as np

ROUND_MODES = ("DPU_ROUND", "STD_ROUND", "PY3_ROUND")
# The DPU's shifts per conv (docs/TOOLCHAIN.md): shift_cut = fp_w + fp_in - fp_out in [0, 16];
# shift_bias = fp_w + fp_in - fp_bias in [min(0, shift_cut - 16), 15].
SHIFT_CUT_RANGE = (0, 16)
SHIFT_BIAS_MAX = 15
# The model-zoo softmax subgraph's output fix point: probabilities in 1/128 steps (1.0 saturates to 127/128).
SOFTMAX_FIX_POINT = 7


def shift_bias_range(shift_cut: int):
    """(lowest, highest) shift_bias the DPU allows for a conv with this shift_cut."""
    return min(0, shift_cut - SHIFT_CUT_RANGE[1]), SHIFT_BIAS_MAX


def round_fixed(x: np.ndarray, mode: str = "DPU_ROUND") -> np.ndarray:
    if mode == "DPU_ROUND":
        return np.floor(x + 0.5)
    if mode == "STD_ROUND":
        return np.sign(x) * np.floor(np.abs(x) + 0.5)
    if mode == "PY3_ROUND":
        return np.round(x)
    raise ValueError(f"unknown round mode {mode!r}; expected one of {ROUND_MODES}")


def int_range(bits: int, signed: bool = True):
    """(lowest, highest) code of a ``bits``-wide integer."""
    return (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if signed else (0, 2**bits - 1)


def squared_error(
    values: np.ndarray, fix_point: int, bits: int = 8, signed: bool = True, mode: str = "DPU_ROUND"
) -> float:
    """Sum of squared errors of ``values`` quantised to ``bits`` at ``fix_point`` (float64, saturated)."""
    v = np.asarray(values, np.float64)
    lo, hi = int_range(bits, signed)
    q = np.clip(round_fixed(v * 2.0**fix_point, mode), lo, hi) * 2.0**-fix_point
    return float(((q - v) ** 2).sum())


def mse_fix_point(
    values: Union[np.ndarray, Sequence[np.ndarray]],
    bits: int = 8,
    signed: bool = True,
    mode: str = "DPU_ROUND",
    candidates: Optional[Iterable[int]] = None,
) -> int:
    """The power-of-two fix point with the least squared quantisation error over ``values`` (one array, or
    several whose errors add up in order); ties go to the coarser fix point, which clips less on unseen data.

    ``candidates`` default: from 2 coarser than the finest fix point that does not clip the largest value to 8
    finer. Used by QAT's initialisation and by the outlier-aware PTQ (interior) fix points.
    """
    arrays = [np.asarray(values)] if isinstance(values, np.ndarray) else [np.asarray(v) for v in values]
    if candidates is None:
        top = max((float(np.abs(a).max()) for a in arrays if a.size), default=0.0)
        if top == 0.0:
            return 0
        start = int(np.floor(np.log2(int_range(bits, signed)[1] / top)))
        candidates = range(start - 2, start + 8)
    best, best_err = None, float("inf")
    for fp in sorted(candidates):
        err = sum(squared_error(a, fp, bits, signed, mode) for a in arrays)
        if best is None or err < best_err:
            best, best_err = fp, err
    return best


def unclipped_fix_point(values: np.ndarray, bits: int = 8, signed: bool = True, mode: str = "STD_ROUND") -> int:
    """The finest power-of-two fix point at which no value's rounded code leaves the ``bits``-wide range (an
    all-zero tensor: 0). The bound ``QatConfig.bias_fix_points="unclipped"`` holds each bias's fix point to."""
    lo, hi = int_range(bits, signed)
    v = np.asarray(values, np.float64)
    top = float(np.abs(v).max()) if v.size else 0.0
    if top == 0.0:
        return 0
    fp = int(np.floor(np.log2(hi / top))) + 1
    while True:
        codes = round_fixed(v * 2.0**fp, mode)
        if codes.min() >= lo and codes.max() <= hi:
            return fp
        fp -= 1


def float2fix(x: np.ndarray, fix_point: int, bit_width: int = 8, mode: str = "DPU_ROUND") -> np.ndarray:
    """Signed fixed point of ``x``: clamp(round(x * 2**fp)) to bit_width bits, as int8 (or int16/32)."""
    lo, hi = int_range(bit_width)
    x = np.asarray(x)
    x = x if x.dtype == np.float32 else x.astype(np.float64)  # scaling by 2**fp is exact in either
    q = np.clip(round_fixed(x * x.dtype.type(2.0**fix_point), mode), lo, hi)
    dtype = np.int8 if bit_width <= 8 else (np.int16 if bit_width <= 16 else np.int32)
    return q.astype(dtype)


def fix2float(q: np.ndarray, fix_point: int) -> np.ndarray:
    return q.astype(np.float32) * np.float32(2.0**-fix_point)


def cpu_softmax(
    semi: np.ndarray, fix_point_in: int, fix_point_out: int = SOFTMAX_FIX_POINT, mode: str = "DPU_ROUND"
) -> np.ndarray:
    """The model-zoo CPU subgraph fix2float -> softmax (last axis) -> float2fix, on int8 NHWC logits.

    The output is int8 on the 2**-fix_point_out grid (7 by default: 1/128 steps, 1.0 saturates
    to 127/128), which is what a compiled model's "DPU softmax" hands back.
    """
    logits = fix2float(semi, fix_point_in)
    logits -= logits.max(axis=-1, keepdims=True)
    e = np.exp(logits)
    e /= e.sum(axis=-1, keepdims=True)
    return float2fix(e, fix_point_out, 8, mode)


@dataclass(frozen=True)
class ModelSoftmax:
    """A model's own softmax on int8 ``semi`` codes, as data: input fix point, output fix point (None: float32
    probabilities, as a softmax without float2fix gives), rounding, and where the recipe came from.

    Placement ps-int8 runs it on the PS; calling it gives NHWC probabilities (int8 codes, or float32).
    """

    fix_point_in: int
    fix_point_out: Optional[int]
    round_mode: str
    source: str

    def __call__(self, semi: np.ndarray) -> np.ndarray:
        if self.fix_point_out is not None:
            return cpu_softmax(semi, self.fix_point_in, self.fix_point_out, self.round_mode)
        logits = fix2float(semi, self.fix_point_in)
        logits -= logits.max(axis=-1, keepdims=True)
        e = np.exp(logits)
        return e / e.sum(axis=-1, keepdims=True)
