"""Per-pair detector and matching metrics on a homography pair (the HPatches protocol of EVALUATION.md).

H maps image 1 to image 2, w(x) = pi(H [x, 1]). A point counts only where it is seen in both images
(w(x) inside image 2 for a point of image 1, w^-1(y) inside image 1 for a point of image 2); of those,
the k best-scoring points of each image are kept, and every metric of the pair uses that one set:

* repeatability (count1 + count2) / (N1 + N2), count1 = #{x : min_y ||w(x) - y|| <= eps} and
  count2 = #{y : min_x ||w(x) - y|| <= eps}, both from the same distance matrix in image-2 pixels;
* localisation error: the mean of those nearest distances over the count1 + count2 correct detections;
* mutual-nearest-neighbour matches of the descriptors, their precision at each threshold and the
  homography correctness at e = 1/3/5 px (RANSAC estimate, mean corner error; homography.py).

``aggregate`` turns per-pair rows into the reported means, including the mean matching accuracy
MMA@t (the mean over pairs of the per-pair precision at t) and the pooled matching precision.
Conventions follow rpautrat/SuperPoint: "inside" is 0 <= x < W, 0 <= y < H; a pair without any
correct detection has no localisation error (NaN, left out of the mean).
"""

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..core.errors import ConfigError
from ..runtime.matching import match_descriptors
from .homography import homography_correctness, match_precision, warp_points

PRECISION_THRESHOLDS = (1.0, 3.0)
CORRECTNESS_THRESHOLDS = (1.0, 3.0, 5.0)


def visible(points: np.ndarray, h: np.ndarray, height: int, width: int) -> np.ndarray:
    """Mask [N]: does H map each point (x, y) inside an image of height x width (0 <= x < W, 0 <= y < H)?"""
    warped = warp_points(points, h)
    with np.errstate(invalid="ignore"):
        return (warped[:, 0] >= 0) & (warped[:, 0] < width) & (warped[:, 1] >= 0) & (warped[:, 1] < height)


def shared_top_k(
    points: np.ndarray, scores: np.ndarray, h: np.ndarray, other_size: Tuple[int, int], k: Optional[int]
) -> np.ndarray:
    """Indices of the ``k`` best-scoring points that H maps inside the other image (all if k is None),
    best first; equal scores keep their order."""
    if k is not None and k <= 0:
        raise ConfigError(f"the number of points to keep (top-k) must be positive, got {k}")
    inside = np.flatnonzero(visible(points, h, *other_size))
    order = inside[np.argsort(-np.asarray(scores, np.float64)[inside], kind="stable")]
    return order if k is None else order[:k]


def pairwise_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[len(a), len(b)] Euclidean distances between two point sets (float64)."""
    a = np.asarray(a, np.float64).reshape(-1, 2)
    b = np.asarray(b, np.float64).reshape(-1, 2)
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))


def repeatability(kp1: np.ndarray, kp2: np.ndarray, h: np.ndarray, epsilon: float = 3.0) -> Dict[str, float]:
    """Repeatability and localisation error of two (already shared, top-k) point sets.

    Returns repeatability (0 when both sets are empty), localisation_error (NaN without a correct
    detection), and the counts count1, count2, n1, n2."""
    if epsilon <= 0:
        raise ConfigError(f"the correctness distance epsilon must be positive, got {epsilon}")
    n1, n2 = len(kp1), len(kp2)
    out = {"repeatability": 0.0, "localisation_error": float("nan"), "count1": 0, "count2": 0, "n1": n1, "n2": n2}
    if n1 == 0 or n2 == 0:
        return out
    dist = pairwise_distances(warp_points(kp1, h), kp2)
    min1, min2 = dist.min(axis=1), dist.min(axis=0)
    ok1, ok2 = min1 <= epsilon, min2 <= epsilon
    count1, count2 = int(ok1.sum()), int(ok2.sum())
    out.update(repeatability=(count1 + count2) / (n1 + n2), count1=count1, count2=count2)
    if count1 + count2:
        out["localisation_error"] = float((min1[ok1].sum() + min2[ok2].sum()) / (count1 + count2))
    return out


def matching_metrics(
    kp1: np.ndarray,
    desc1: np.ndarray,
    kp2: np.ndarray,
    desc2: np.ndarray,
    h: np.ndarray,
    height: int,
    width: int,
    precision_thresholds: Sequence[float] = PRECISION_THRESHOLDS,
    correctness_thresholds: Sequence[float] = CORRECTNESS_THRESHOLDS,
) -> Dict[str, float]:
    """Mutual-nearest-neighbour matches, their precision@t px and the homography correctness@e px
    (corner error over image 1's height x width) of one pair."""
    m = match_descriptors(desc1, desc2)
    row = {"matches": len(m)}
    row.update(match_precision(kp1, kp2, m.pairs, h, precision_thresholds))
    row.update(homography_correctness(kp1, kp2, m.pairs, h, height, width, correctness_thresholds))
    return row


def pair_metrics(
    features1,
    features2,
    h: np.ndarray,
    size1: Tuple[int, int],
    size2: Tuple[int, int],
    top_k: Optional[int] = 1000,
    epsilon: float = 3.0,
) -> Dict[str, float]:
    """Every metric of one pair from two Features (keypoints, scores, descriptors) of images of
    size1 and size2 (H, W): the shared top-k points, repeatability, localisation error, matching."""
    idx1 = shared_top_k(features1.keypoints, features1.scores, h, size2, top_k)
    idx2 = shared_top_k(features2.keypoints, features2.scores, np.linalg.inv(h), size1, top_k)
    kp1, kp2 = features1.keypoints[idx1], features2.keypoints[idx2]
    rep = repeatability(kp1, kp2, h, epsilon)
    row = {
        "keypoints1": len(idx1),
        "keypoints2": len(idx2),
        "repeatability": rep["repeatability"],
        "localisation_error": rep["localisation_error"],
    }
    thresholds = sorted(set(PRECISION_THRESHOLDS) | {float(epsilon)})
    row.update(
        matching_metrics(
            kp1, features1.descriptors[idx1], kp2, features2.descriptors[idx2], h, size1[0], size1[1], thresholds
        )
    )
    return row


def aggregate(rows: List[Dict[str, float]], epsilon: float = 3.0) -> Dict[str, float]:
    """The reported means of per-pair rows (``pair_metrics``): repeatability, localisation error
    (over pairs that have correct detections), homography correctness@e, matches, keypoints,
    MMA@t (mean over pairs of precision@t), and the pooled matching precision at epsilon
    (all correct matches / all matches)."""
    if not rows:
        raise ConfigError("no pairs to aggregate")

    def column(key):
        return np.array([r[key] for r in rows], np.float64)

    loc = column("localisation_error")
    matches = column("matches")
    out = {
        "pairs": len(rows),
        "repeatability": float(column("repeatability").mean()),
        "localisation_error": float(np.mean(loc[np.isfinite(loc)])) if np.isfinite(loc).any() else float("nan"),
    }
    for e in CORRECTNESS_THRESHOLDS:
        out[f"homography@{e:g}px"] = float(column(f"homography@{e:g}px").mean())
    out["keypoints"] = float(((column("keypoints1") + column("keypoints2")) / 2).mean())
    out["matches"] = float(matches.mean())
    correct = (column(f"precision@{epsilon:g}px") * matches).sum()
    out["matching_precision"] = float(correct / matches.sum()) if matches.sum() else 0.0
    for t in PRECISION_THRESHOLDS:
        out[f"MMA@{t:g}px"] = float(column(f"precision@{t:g}px").mean())
    return out
