"""Pictures of keypoints and matches, drawn with OpenCV (no matplotlib needed, runs on the board)."""

from typing import Optional

import cv2
import numpy as np

from ..runtime.preprocess import to_grey_float


def _bgr(image: np.ndarray) -> np.ndarray:
    grey = (to_grey_float(image) * 255.0 + 0.5).astype(np.uint8)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def draw_keypoints(image: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """The image in grey with keypoints as green dots."""
    canvas = _bgr(image)
    for x, y in np.round(keypoints).astype(int):
        cv2.circle(canvas, (int(x), int(y)), 2, (0, 255, 0), -1, cv2.LINE_AA)
    return canvas


def draw_matches(
    image1, image2, kp1, kp2, pairs, correct: Optional[np.ndarray] = None, title: Optional[str] = None
) -> np.ndarray:
    """Both images side by side with match lines: green correct, red wrong (blue if unknown); ``title`` and the
    colour legend are written in a band above the images."""
    a, b = _bgr(image1), _bgr(image2)
    height = max(a.shape[0], b.shape[0])
    canvas = np.zeros((height, a.shape[1] + b.shape[1], 3), np.uint8)
    canvas[: a.shape[0], : a.shape[1]] = a
    canvas[: b.shape[0], a.shape[1] :] = b
    shift = np.array([a.shape[1], 0])
    for k, (i, j) in enumerate(pairs):
        colour = (255, 128, 0) if correct is None else ((0, 200, 0) if correct[k] else (0, 0, 255))
        p = tuple(int(v) for v in np.round(kp1[i]))
        q = tuple(int(v) for v in np.round(kp2[j] + shift))
        cv2.line(canvas, p, q, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, p, 2, colour, -1, cv2.LINE_AA)
        cv2.circle(canvas, q, 2, colour, -1, cv2.LINE_AA)
    if title is None:
        return canvas
    band = np.full((48, canvas.shape[1], 3), 255, np.uint8)
    cv2.putText(band, title, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    legend = [("within 3 px of the ground truth", (0, 200, 0)), ("not", (0, 0, 255))] if correct is not None else []
    x = 8
    for text, colour in legend:
        cv2.line(band, (x, 38), (x + 24, 38), colour, 2, cv2.LINE_AA)
        cv2.putText(band, text, (x + 30, 42), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        x += 30 + cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0] + 24
    return np.concatenate([band, canvas])
