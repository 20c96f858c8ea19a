"""Plain reference post-processing: the algorithm of the original SuperPoint demo, written for clarity.

Dense softmax over the whole [65, Hc, Wc] map, depth-to-space to a full heatmap, a
Python-loop greedy NMS on a padded grid, border removal, top-k, and a per-point bilinear
sample of the dense L2-normalised descriptor map. It is the yardstick that the tests compare
the fast post-processing with, and the baseline of ``superpoint-dpu bench postprocess``.
"""

import math

import numpy as np

from ..core.contract import CELL, DEFAULT_BORDER, DEFAULT_MAX_KEYPOINTS, DEFAULT_NMS_RADIUS, DEFAULT_THRESHOLD


def reference_softmax(semi_chw: np.ndarray) -> np.ndarray:
    """[65, Hc, Wc] probabilities (float64), max-shifted for stability."""
    logits = semi_chw.astype(np.float64)
    e = np.exp(logits - logits.max(axis=0, keepdims=True))
    return e / e.sum(axis=0, keepdims=True)


def reference_heatmap(prob_chw: np.ndarray) -> np.ndarray:
    """Depth-to-space of the 64 non-dustbin channels: [H, W] with H = 8 Hc."""
    _, hc, wc = prob_chw.shape
    heat = np.zeros((hc * CELL, wc * CELL), prob_chw.dtype)
    for channel in range(CELL * CELL):
        i, j = divmod(channel, CELL)
        heat[i::CELL, j::CELL] = prob_chw[channel]
    return heat


def reference_nms(ys, xs, scores, shape, radius: int):
    """Greedy NMS, one candidate at a time, best score first (ties: row-major order)."""
    height, width = shape
    order = sorted(range(len(scores)), key=lambda i: (-float(scores[i]), int(ys[i]) * width + int(xs[i])))
    taken = np.zeros((height + 2 * radius, width + 2 * radius), bool)
    keep = []
    for i in order:
        y, x = int(ys[i]) + radius, int(xs[i]) + radius
        if not taken[y, x]:
            keep.append(i)
            taken[y - radius : y + radius + 1, x - radius : x + radius + 1] = True
    return np.array(keep, dtype=np.int64)


def reference_sample(desc_chw: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Per-point bilinear sample of the L2-normalised dense map at ((x-3.5)/8, (y-3.5)/8), normalised."""
    channels, hc, wc = desc_chw.shape
    dense = desc_chw.astype(np.float64)
    dense = dense / np.maximum(np.linalg.norm(dense, axis=0, keepdims=True), 1e-12)
    out = np.zeros((len(xy), channels))
    for k, (x, y) in enumerate(xy):
        cx = min(max((x - 3.5) / CELL, 0.0), wc - 1)
        cy = min(max((y - 3.5) / CELL, 0.0), hc - 1)
        x0, y0 = min(int(math.floor(cx)), wc - 2), min(int(math.floor(cy)), hc - 2)
        ax, ay = cx - x0, cy - y0
        v = (
            (1 - ax) * (1 - ay) * dense[:, y0, x0]
            + ax * (1 - ay) * dense[:, y0, x0 + 1]
            + (1 - ax) * ay * dense[:, y0 + 1, x0]
            + ax * ay * dense[:, y0 + 1, x0 + 1]
        )
        out[k] = v / max(np.linalg.norm(v), 1e-12)
    return out.astype(np.float32)


def reference_postprocess(
    semi_hwc,
    desc_hwc,
    threshold=DEFAULT_THRESHOLD,
    radius=DEFAULT_NMS_RADIUS,
    border=DEFAULT_BORDER,
    max_keypoints=DEFAULT_MAX_KEYPOINTS,
):
    """(keypoints [N, 2] (x, y), scores [N], descriptors [N, 256]) from float [Hc, Wc, C] heads."""
    prob = reference_softmax(np.transpose(semi_hwc, (2, 0, 1)))
    heat = reference_heatmap(prob[:-1]).astype(np.float32)
    ys, xs = np.nonzero(heat >= np.float32(threshold))
    scores = heat[ys, xs]
    keep = reference_nms(ys, xs, scores, heat.shape, radius)
    height, width = heat.shape
    keep = [i for i in keep if border <= xs[i] < width - border and border <= ys[i] < height - border]
    keep = np.array(keep[:max_keypoints], dtype=np.int64)
    xy = np.stack([xs[keep], ys[keep]], axis=1).astype(np.float32) if len(keep) else np.zeros((0, 2), np.float32)
    desc = reference_sample(np.transpose(desc_hwc, (2, 0, 1)), xy)
    return xy, scores[keep].astype(np.float32), desc
