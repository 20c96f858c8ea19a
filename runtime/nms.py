"""Exact greedy non-maximum suppression, vectorised.

The greedy algorithm: visit candidates by descending score (ties: row-major pixel order),
keep one unless an already kept one lies in the (2r+1) x (2r+1) square around it.
Computed here in rounds: every undecided candidate that has the highest priority among the
undecided ones in its square is kept (no undecided candidate can suppress it, and a decided
neighbour of higher priority must have been suppressed), then everything in the squares of
the newly kept is removed. The first rounds use max filters over the whole image; once few
candidates are left, the same tests gather their squares directly; the last handful is
finished by the greedy loop itself. Every round keeps or removes exactly what greedy would.
"""

import cv2
import numpy as np

_LOOP_BELOW = 24  # undecided candidates left for the plain greedy loop
_GATHER_FRACTION = 0.25  # gather squares instead of filtering the image below this share of its area


def priority_order(scores: np.ndarray, ys: np.ndarray, xs: np.ndarray, width: int) -> np.ndarray:
    """Candidate indices by descending score, ties in row-major pixel order.

    Scores are non-negative floats, whose IEEE bit patterns sort like the values, so one
    int64 key (inverted score bits, then pixel index) gives the order in a single argsort.
    """
    pixel = ys.astype(np.int64) * width + xs
    if len(scores) and (scores.min() < 0 or not np.all(np.isfinite(scores))):
        return np.lexsort((pixel, -scores))
    bits = np.ascontiguousarray(scores, dtype=np.float32).view(np.int32).astype(np.int64)
    return np.argsort(((0x7FFFFFFF - bits) << 32) | pixel)


def nms(ys: np.ndarray, xs: np.ndarray, scores: np.ndarray, shape, radius: int) -> np.ndarray:
    """Indices of the candidates greedy NMS keeps, in priority order (best first).

    ``ys``, ``xs`` are integer pixel positions (unique), ``scores`` their scores, ``shape`` (H, W).
    """
    height, width = shape
    order = priority_order(scores, ys, xs, width)
    n = len(order)
    if n == 0 or radius <= 0:
        return order
    r, side = radius, 2 * radius + 1
    padded_width = width + 2 * r
    # Flat positions in images padded by r on each side, so every square lies inside.
    pos = (ys[order].astype(np.int64) + r) * padded_width + (xs[order] + r)
    square = (np.arange(-r, r + 1)[:, None] * padded_width + np.arange(-r, r + 1)[None, :]).ravel()
    # Rank image: n for the best candidate down to 1, 0 where there is none or it is decided
    # (uint16 when it fits: its max filter is several times faster than float32's, exact to 2**24).
    rank = np.zeros((height + 2 * r, padded_width), np.uint16 if n < 65535 else np.float32)
    rank_flat = rank.reshape(-1)
    rank_flat[pos] = np.arange(n, 0, -1)
    kernel = np.ones((side, side), np.uint8)
    marks = np.zeros(rank.shape, np.uint8)
    marks_flat = marks.reshape(-1)
    kept = np.zeros(n, bool)
    undecided = np.arange(n)
    while len(undecided) >= _LOOP_BELOW:
        upos = pos[undecided]
        full_image = len(undecided) * square.size > _GATHER_FRACTION * rank.size
        if full_image:
            best = cv2.dilate(rank, kernel).reshape(-1)[upos]
        else:
            best = rank_flat[upos[:, None] + square].max(axis=1)
        winners = undecided[best == rank_flat[upos]]
        kept[winners] = True
        marks_flat[pos[winners]] = 1
        if full_image:
            covered = cv2.dilate(marks, kernel).reshape(-1)[upos] > 0
        else:
            covered = marks_flat[upos[:, None] + square].any(axis=1)
        marks_flat[pos[winners]] = 0
        rank_flat[upos[covered]] = 0
        undecided = undecided[~covered]
    if len(undecided):
        # What is left is uncovered by every square kept so far: only squares kept here can cover it.
        taken = np.zeros(rank.size, bool)
        for i in undecided:  # ascending index = descending priority
            if not taken[pos[i]]:
                kept[i] = True
                taken[pos[i] + square] = True
    return order[np.flatnonzero(kept)]
