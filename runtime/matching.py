"""Mutual-nearest-neighbour matching of L2 descriptors, with optional ratio test and distance cap."""

from dataclasses import dataclass
from typing import Optional

import numpy as np


@dataclass
class Matches:
    """Index pairs [M, 2] (into the first and second set) and their L2 distances [M]."""

    pairs: np.ndarray
    distances: np.ndarray

    def __len__(self) -> int:
        return len(self.pairs)


def squared_distances(d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """[N1, N2] squared L2 distances (float32, clipped at 0 against rounding)."""
    d1 = np.asarray(d1, np.float32)
    d2 = np.asarray(d2, np.float32)
    sq = (np.einsum("ij,ij->i", d1, d1)[:, None] + np.einsum("ij,ij->i", d2, d2)[None, :]) - 2.0 * (d1 @ d2.T)
    return np.maximum(sq, 0.0, out=sq)


def match_descriptors(
    d1: np.ndarray,
    d2: np.ndarray,
    mutual: bool = True,
    ratio: Optional[float] = None,
    max_distance: Optional[float] = None,
) -> Matches:
    """Nearest neighbour of each row of d1 in d2; kept if mutual (optional), passing Lowe's
    ratio test d_1st < ratio * d_2nd (optional) and d_1st <= max_distance (optional)."""
    d1 = np.asarray(d1)
    d2 = np.asarray(d2)
    if d1.ndim != 2 or d2.ndim != 2 or (d1.size and d2.size and d1.shape[1] != d2.shape[1]):
        raise ValueError(f"descriptors must be [N, D] arrays of the same D, got {d1.shape} and {d2.shape}")
    if len(d1) == 0 or len(d2) == 0:
        return Matches(np.zeros((0, 2), np.int64), np.zeros(0, np.float32))
    sq = squared_distances(d1, d2)
    rows = np.arange(len(d1))
    nn12 = sq.argmin(axis=1)
    best = sq[rows, nn12]
    keep = np.ones(len(d1), bool)
    if mutual:
        keep &= sq.argmin(axis=0)[nn12] == rows
    if ratio is not None:
        if len(d2) < 2:
            keep[:] = False
        else:
            second = np.partition(sq, 1, axis=1)[:, 1]
            keep &= best < (ratio * ratio) * second
    if max_distance is not None:
        keep &= best <= max_distance * max_distance
    pairs = np.stack([rows[keep], nn12[keep]], axis=1)
    return Matches(pairs.astype(np.int64), np.sqrt(best[keep]).astype(np.float32))
