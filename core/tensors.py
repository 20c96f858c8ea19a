"""Backend tensor metadata and the one place where NCHW (model code) becomes NHWC (backends)."""

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np


@dataclass(frozen=True)
class TensorInfo:
    """A backend tensor: name, NHWC shape (-1 = any size), dtype, and fix point for int8 tensors.

    An int8 tensor holds real = q * 2**-fix_point; float tensors have ``fix_point`` None.
    """

    name: str
    shape: Tuple[int, ...]
    dtype: str
    fix_point: Optional[int] = None

    @property
    def scale(self) -> float:
        return 1.0 if self.fix_point is None else 2.0**-self.fix_point


def nchw_to_nhwc(array: np.ndarray) -> np.ndarray:
    """[B, C, H, W] -> C-contiguous [B, H, W, C]."""
    return np.ascontiguousarray(np.transpose(array, (0, 2, 3, 1)))


def nhwc_to_nchw(array: np.ndarray) -> np.ndarray:
    """[B, H, W, C] -> C-contiguous [B, C, H, W]."""
    return np.ascontiguousarray(np.transpose(array, (0, 3, 1, 2)))


def dequantize(array: np.ndarray, fix_point: Optional[int]) -> np.ndarray:
    """float32 values of a backend tensor (int8 with its fix point, or float as it is)."""
    if fix_point is None:
        return array.astype(np.float32, copy=False)
    return array.astype(np.float32) * np.float32(2.0**-fix_point)
