"""DPU fixed-point arithmetic on the host: quantise / dequantise with power-of-two scales, and the
CPU-subgraph ops of compiled models (fix2float -> softmax -> float2fix) run exactly on the PS.

real = q * 2**-fix_point, q int8 in [-128, 127]. Rounding modes as in XIR:
"DPU_ROUND" (activations, the network input): floor(x + 0.5), ties up;
"STD_ROUND" (weights, bias): std::round, ties away from zero;
"PY3_ROUND": ties to even (what onnxruntime's QuantizeLinear does).
"""
import numpy as np

ROUND_MODES = ("DPU_ROUND", "STD_ROUND", "PY3_ROUND")
# The DPU's shifts per conv (docs/TOOLCHAIN.md): shift_cut = fp_w + fp_in - fp_out in [0, 16];
# shift_bias = fp_w + fp_in - fp_bias in [min(0, shift_cut - 16), 15].
SHIFT_CUT_RANGE = (0, 16)
SHIFT_BIAS_MAX = 15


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


def float2fix(x: np.ndarray, fix_point: int, bit_width: int = 8, mode: str = "DPU_ROUND") -> np.ndarray:
    """Signed fixed point of ``x``: clamp(round(x * 2**fp)) to bit_width bits, as int8 (or int16/32)."""
    lo, hi = -(2 ** (bit_width - 1)), 2 ** (bit_width - 1) - 1
    x = np.asarray(x)
    x = x if x.dtype == np.float32 else x.astype(np.float64)  # scaling by 2**fp is exact in either
    q = np.clip(round_fixed(x * x.dtype.type(2.0 ** fix_point), mode), lo, hi)
    dtype = np.int8 if bit_width <= 8 else (np.int16 if bit_width <= 16 else np.int32)
    return q.astype(dtype)


def fix2float(q: np.ndarray, fix_point: int) -> np.ndarray:
    return q.astype(np.float32) * np.float32(2.0 ** -fix_point)


def cpu_softmax(semi: np.ndarray, fix_point_in: int, fix_point_out: int = 7,
                mode: str = "DPU_ROUND") -> np.ndarray:
    """The model-zoo CPU subgraph fix2float -> softmax (last axis) -> float2fix, on int8 NHWC logits.

    The output is int8 on the 2**-fix_point_out grid (7 by default: 1/128 steps, 1.0 saturates
    to 127/128), which is what a compiled model's "DPU softmax" hands back.
    """
    logits = fix2float(semi, fix_point_in)
    logits -= logits.max(axis=-1, keepdims=True)
    e = np.exp(logits)
    e /= e.sum(axis=-1, keepdims=True)
    return float2fix(e, fix_point_out, 8, mode)
