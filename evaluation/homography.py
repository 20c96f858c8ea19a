"""Homographies: reading HPatches-style H files, warping points, and match precision against ground truth."""

import math
from pathlib import Path
from typing import Dict, Sequence

import numpy as np

from ..core.errors import SuperPointDpuError
from ..core.geometry import warp_points


class HomographyError(SuperPointDpuError, ValueError):
    """A homography file is missing or does not hold a valid 3x3 matrix."""


def read_homography(path) -> np.ndarray:
    """The 3x3 matrix in a text file (HPatches ``H_1_k``: x_k ~ H x_1)."""
    path = Path(path)
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise HomographyError(f"cannot read a homography from {path}: {exc}") from exc
    if values.size != 9 or not np.all(np.isfinite(values)):
        raise HomographyError(f"{path} must hold 9 finite numbers (a 3x3 matrix), found {values.size}")
    h = values.reshape(3, 3)
    if abs(np.linalg.det(h)) < 1e-12:
        raise HomographyError(f"{path} holds a singular matrix")
    return h


def match_errors(kp1: np.ndarray, kp2: np.ndarray, pairs: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Reprojection error ||H x1 - x2|| in image-2 pixels of each matched pair."""
    if len(pairs) == 0:
        return np.zeros(0)
    warped = warp_points(kp1[pairs[:, 0]], h)
    return np.linalg.norm(warped - kp2[pairs[:, 1]], axis=1)


def match_precision(kp1, kp2, pairs, h, thresholds: Sequence[float] = (1.0, 3.0)) -> Dict[str, float]:
    """Fraction of matches within each threshold of the ground truth (0 when there are none)."""
    errors = match_errors(np.asarray(kp1), np.asarray(kp2), np.asarray(pairs), h)
    return {f"precision@{t:g}px": float(np.mean(errors <= t)) if len(errors) else 0.0 for t in thresholds}


def corner_error(h_est: np.ndarray, h_gt: np.ndarray, height: int, width: int) -> float:
    """Mean distance between the four image corners mapped by the estimate and by the truth."""
    corners = np.array([[0, 0], [width - 1, 0], [0, height - 1], [width - 1, height - 1]], np.float64)
    return float(np.mean(np.linalg.norm(warp_points(corners, h_est) - warp_points(corners, h_gt), axis=1)))


def homography_auc(error, threshold: float) -> float:
    """One pair's share of the area under the homography recall curve up to ``threshold`` px: max(0, 1 - e / t).

    Its mean over pairs is the area under H@s for s from 0 to t, divided by t (so AUC@3 is the mean of H@s over
    s <= 3 px): the homography AUC that SuperGlue and LightGlue report. They integrate the recall curve by
    trapezoids over the sorted errors, which adds up to half a step (0.5 / pairs); this is its exact area. A pair
    with no estimate (error None, NaN or inf) scores 0, as it fails H@s at every s. Unlike H@t it moves with the
    error of every pair under t, not only of those that cross t."""
    if error is None or not math.isfinite(float(error)):
        return 0.0
    return max(0.0, 1.0 - float(error) / threshold)


def estimate_homography(kp1: np.ndarray, kp2: np.ndarray, pairs: np.ndarray, reproj: float = 3.0):
    """RANSAC homography (cv2.findHomography, threshold 3 px) from matched points, or None."""
    import cv2

    if len(pairs) < 4:
        return None
    src = np.asarray(kp1, np.float64)[pairs[:, 0]]
    dst = np.asarray(kp2, np.float64)[pairs[:, 1]]
    h, _ = cv2.findHomography(src, dst, cv2.RANSAC, reproj)
    return h


def homography_correctness(
    kp1, kp2, pairs, h_gt, height: int, width: int, thresholds: Sequence[float] = (1.0, 3.0, 5.0)
) -> Dict[str, float]:
    """1.0/0.0 per threshold e: is the corner error of the RANSAC estimate <= e (image 1's size)."""
    h = estimate_homography(kp1, kp2, np.asarray(pairs))
    err = corner_error(h, h_gt, height, width) if h is not None else float("inf")
    out = {f"homography@{e:g}px": float(err <= e) for e in thresholds}
    out["corner_error"] = err
    return out
