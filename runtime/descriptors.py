"""Descriptors at keypoints: bilinear samples of the L2-normalised coarse map, then L2-normalised.

Cell m covers pixels 8m ... 8m+7 with centre 8m + 3.5, so pixel x sits at coarse coordinate
(x - 3.5) / 8; coordinates are clamped to the map. Only the four neighbours of each point are
normalised, not the whole dense map (same result, less work).
"""

import numpy as np

from ..core.contract import CELL

_EPS = 1e-12


def coarse_coordinates(xy: np.ndarray, map_height: int, map_width: int):
    """(x0, y0, x1, y1, wx, wy): neighbour cells and bilinear weights of pixel positions xy [N, 2]."""
    # float32 is exact here: pixel coordinates below 2**20, divided by 8
    cx = np.clip((np.asarray(xy[:, 0], np.float32) - np.float32(3.5)) * np.float32(1 / CELL), 0, map_width - 1)
    cy = np.clip((np.asarray(xy[:, 1], np.float32) - np.float32(3.5)) * np.float32(1 / CELL), 0, map_height - 1)
    x0 = np.minimum(cx.astype(np.int64), max(map_width - 2, 0))  # cx >= 0: truncation is floor
    y0 = np.minimum(cy.astype(np.int64), max(map_height - 2, 0))
    x1 = np.minimum(x0 + 1, map_width - 1)
    y1 = np.minimum(y0 + 1, map_height - 1)
    return x0, y0, x1, y1, (cx - x0).astype(np.float32), (cy - y0).astype(np.float32)


def sample_descriptors(coarse: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """[N, C] float32 unit descriptors from a coarse map [Hc, Wc, C] (float or int8) at xy [N, 2]."""
    hc, wc, channels = coarse.shape
    if len(xy) == 0:
        return np.zeros((0, channels), np.float32)
    x0, y0, x1, y1, wx, wy = coarse_coordinates(xy, hc, wc)
    flat = coarse.reshape(hc * wc, channels)
    n = len(xy)
    corners = np.concatenate([y0 * wc + x0, y0 * wc + x1, y1 * wc + x0, y1 * wc + x1])
    weights = np.concatenate([(1 - wx) * (1 - wy), wx * (1 - wy), (1 - wx) * wy, wx * wy])
    vectors = np.take(flat, corners, axis=0, mode="clip").astype(np.float32, copy=False)
    norms = np.sqrt(np.einsum("ij,ij->i", vectors, vectors))
    factors = (weights / np.maximum(norms, _EPS)).reshape(4, n)
    out = np.einsum("kn,knc->nc", factors, vectors.reshape(4, n, channels))
    out *= (np.float32(1.0) / np.maximum(np.sqrt(np.einsum("ij,ij->i", out, out)), _EPS))[:, None]
    return out
