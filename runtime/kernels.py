"""Compiled (numba) kernels of the post-processing: each is one pass over its data in place of many numpy calls.

Imported only through ``runtime.compiled.kernels()``, never at module import of board code, and only where numba is
installed (``pip install superpoint-dpu[fast]``). Each kernel does the float32 arithmetic of its numpy counterpart
in the same order, so keypoints and scores are bit-identical to the numpy path (tests/test_compiled.py):

- ``cell_maxima``: the best position's logit and the dustbin's, per cell, from NHWC logits without transposing
  them (``softmax.cell_probabilities``);
- ``point_keys``: the softmax's normalisation (each cell's sum accumulated channel by channel, as numpy's axis-0
  sum), the threshold and depth-to-space, giving every candidate as one int64 priority key;
- ``greedy_nms``: greedy NMS over the sorted keys, border removal and top-k;
- ``bilinear_descriptors``: ``descriptors.sample_descriptors`` point by point (its sums in another order, so
  descriptors agree to float32 rounding, not bit for bit).
"""

import numba as nb
import numpy as np

_OPTIONS = dict(cache=True, nogil=True)
_POINTS = 64
_CELL = 8


@nb.njit(**_OPTIONS)
def cell_maxima(flat):
    """(best [K], dustbin [K]) of NHWC logits [K, 65], in their dtype; eight partial maxima per cell for speed."""
    k = flat.shape[0]
    best = np.empty(k, flat.dtype)
    dustbin = np.empty(k, flat.dtype)
    for i in range(k):
        row = flat[i]
        m0, m1, m2, m3, m4, m5, m6, m7 = row[0], row[1], row[2], row[3], row[4], row[5], row[6], row[7]
        for c in range(8, _POINTS, 8):
            m0 = max(m0, row[c])
            m1 = max(m1, row[c + 1])
            m2 = max(m2, row[c + 2])
            m3 = max(m3, row[c + 3])
            m4 = max(m4, row[c + 4])
            m5 = max(m5, row[c + 5])
            m6 = max(m6, row[c + 6])
            m7 = max(m7, row[c + 7])
        best[i] = max(max(max(m0, m1), max(m2, m3)), max(max(m4, m5), max(m6, m7)))
        dustbin[i] = row[_POINTS]
    return best, dustbin


@nb.njit(**_OPTIONS, inline="always")
def _emit(row, inverse, thr, cell, map_width, keys, n, score, bits):
    """Append the keys of one cell's points >= thr (probability = row value * inverse); the new count."""
    width = map_width * _CELL
    cell_y, cell_x = cell // map_width, cell % map_width
    for c in range(_POINTS):
        score[0] = row[c] * inverse
        if score[0] >= thr:
            pixel = (cell_y * _CELL + c // _CELL) * width + cell_x * _CELL + c % _CELL
            keys[n] = ((np.int64(0x7FFFFFFF) - bits[0]) << 32) | pixel
            n += 1
    return n


@nb.njit(**_OPTIONS)
def point_keys(values, cells, threshold, map_width, normalise):
    """(keys int64 [n], count) of the points whose probability reaches ``threshold``, each as inverted score bits
    << 32 | pixel (the priority key of ``nms.priority_order``).

    ``values`` [S, 65] (NHWC rows of ``cells``) are exponentials when ``normalise``: probability = value * (1 /
    the row's sum), the sum accumulated channel by channel as numpy's axis-0 sum does. Else they are
    probabilities (the dustbin column unused). Four cells go side by side, for instruction-level parallelism;
    cells whose best value cannot reach the threshold are skipped whole (rounding is monotone: the test is exact).
    """
    count = values.shape[0]
    thr = np.float32(threshold)
    keys = np.empty(_POINTS * count, np.int64)
    score = np.empty(1, np.float32)
    bits = score.view(np.int32)
    totals = np.empty(count, np.float32)
    bests = np.empty(count, np.float32)
    full = count - count % 4
    for j in range(0, full, 4):
        r0, r1, r2, r3 = values[j], values[j + 1], values[j + 2], values[j + 3]
        t0, t1, t2, t3 = r0[0], r1[0], r2[0], r3[0]
        b0, b1, b2, b3 = t0, t1, t2, t3
        for c in range(1, _POINTS):
            t0 += r0[c]
            t1 += r1[c]
            t2 += r2[c]
            t3 += r3[c]
            b0 = max(b0, r0[c])
            b1 = max(b1, r1[c])
            b2 = max(b2, r2[c])
            b3 = max(b3, r3[c])
        totals[j], totals[j + 1], totals[j + 2], totals[j + 3] = t0, t1, t2, t3
        bests[j], bests[j + 1], bests[j + 2], bests[j + 3] = b0, b1, b2, b3
    for j in range(full, count):
        row = values[j]
        t, b = row[0], row[0]
        for c in range(1, _POINTS):
            t += row[c]
            b = max(b, row[c])
        totals[j], bests[j] = t, b
    n = 0
    for j in range(count):
        row = values[j]
        inverse = np.float32(1.0)
        if normalise:
            for c in range(_POINTS, row.shape[0]):
                totals[j] += row[c]
            inverse = np.float32(1.0) / totals[j]
        if bests[j] * inverse >= thr:
            n = _emit(row, inverse, thr, cells[j], map_width, keys, n, score, bits)
    return keys, n


@nb.njit(**_OPTIONS)
def greedy_nms(keys, height, width, radius, border, max_keypoints):
    """The sorted keys greedy NMS keeps and that lie inside the border, best first, at most ``max_keypoints``
    (< 0: all). Border points take part in the suppression, as in the numpy path."""
    padded = width + 2 * radius
    taken = np.zeros((height + 2 * radius) * padded, np.uint8)
    kept = np.empty(len(keys), np.int64)
    n = 0
    for key in keys:
        if max_keypoints >= 0 and n >= max_keypoints:
            break
        pixel = key & 0xFFFFFFFF
        y, x = pixel // width, pixel % width
        centre = (y + radius) * padded + x + radius
        if taken[centre]:
            continue
        for dy in range(-radius, radius + 1):
            start = centre + dy * padded - radius
            taken[start : start + 2 * radius + 1] = 1
        if border <= x < width - border and border <= y < height - border:
            kept[n] = key
            n += 1
    return kept[:n]


@nb.njit(**_OPTIONS, fastmath={"reassoc", "contract", "nsz"})
def bilinear_descriptors(coarse, xy):
    """[N, C] float32 unit descriptors: the bilinear sample of the L2-normalised map at xy, L2-normalised."""
    hc, wc, channels = coarse.shape
    flat = coarse.reshape(hc * wc, channels)
    out = np.empty((xy.shape[0], channels), np.float32)
    acc = np.empty(channels, np.float32)
    one, eps = np.float32(1.0), np.float32(1e-12)
    for i in range(xy.shape[0]):
        cx = min(max((np.float32(xy[i, 0]) - np.float32(3.5)) * np.float32(0.125), np.float32(0)), np.float32(wc - 1))
        cy = min(max((np.float32(xy[i, 1]) - np.float32(3.5)) * np.float32(0.125), np.float32(0)), np.float32(hc - 1))
        x0, y0 = min(int(cx), max(wc - 2, 0)), min(int(cy), max(hc - 2, 0))
        x1, y1 = min(x0 + 1, wc - 1), min(y0 + 1, hc - 1)
        wx, wy = cx - np.float32(x0), cy - np.float32(y0)
        acc[:] = 0
        for corner in range(4):
            cell = (y0 if corner < 2 else y1) * wc + (x0 if corner % 2 == 0 else x1)
            weight = (wx if corner % 2 else one - wx) * (wy if corner >= 2 else one - wy)
            row = flat[cell]
            squares = np.float32(0)
            for c in range(channels):
                v = np.float32(row[c])
                squares += v * v
            factor = weight / max(np.sqrt(squares), eps)
            for c in range(channels):
                acc[c] += factor * np.float32(row[c])
        squares = np.float32(0)
        for c in range(channels):
            squares += acc[c] * acc[c]
        inverse = one / max(np.sqrt(squares), eps)
        for c in range(channels):
            out[i, c] = acc[c] * inverse
    return out
