"""Mapping points by a 3x3 homography: shared by the training data (quantize/qat) and the metrics (evaluation)."""

import numpy as np


def warp_points(points: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Points [N, 2] (x, y) mapped by H (points at infinity become inf)."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    homog = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ h.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return homog[:, :2] / homog[:, 2:3]
