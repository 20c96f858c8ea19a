"""Homographies: reading HPatches-style H files, warping points, and match precision against ground truth."""
from pathlib import Path
from typing import Dict, Sequence

import numpy as np

from ..runtime.errors import SuperPointDpuError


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


def warp_points(points: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Points [N, 2] (x, y) mapped by H (points at infinity become inf)."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    homog = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ h.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return homog[:, :2] / homog[:, 2:3]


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


def fit_image(image: np.ndarray, height: int, width: int):
    """(image resized to cover HxW with its aspect ratio kept, then centre-cropped; 3x3 T with x' = T x)."""
    import cv2

    h0, w0 = image.shape[:2]
    scale = max(height / h0, width / w0)
    new_h, new_w = max(height, int(round(h0 * scale))), max(width, int(round(w0 * scale)))
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    resized = cv2.resize(image, (new_w, new_h), interpolation=interp)
    y0, x0 = (new_h - height) // 2, (new_w - width) // 2
    sx, sy = new_w / w0, new_h / h0
    # Pixel centres at integer coordinates: x' = s (x + 0.5) - 0.5 - offset.
    t = np.array([[sx, 0, 0.5 * sx - 0.5 - x0], [0, sy, 0.5 * sy - 0.5 - y0], [0, 0, 1]])
    return np.ascontiguousarray(resized[y0:y0 + height, x0:x0 + width]), t
