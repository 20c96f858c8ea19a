"""Anchor rows that are not SuperPoint: OpenCV's SIFT and ORB through the same pairs, matching and metrics.

``OpenCvDetector`` answers ``detect_placements`` as a SuperPoint pipeline does, so ``eval hpatches`` scores it
unchanged: mutual-nearest-neighbour matching on L2-normalised descriptors. ORB's 256-bit descriptors become ±1
vectors scaled to unit length, on which the L2 order is the Hamming order, so the matches are those of Hamming
matching. Keypoints are OpenCV's (x, y), pixel centres at integers, as ours; scores are OpenCV's responses.
"""

import time
from typing import Dict, Optional, Sequence

import cv2
import numpy as np

from ..core.errors import ConfigError
from ..runtime.pipeline import Features

ANCHORS = ("sift", "orb")


class OpenCvDetector:
    """SIFT or ORB with at most ``max_keypoints`` points (None: SIFT's all, ORB's 5000)."""

    has_placements = False  # one configuration, named after the detector

    def __init__(self, kind: str, max_keypoints: Optional[int] = None):
        if kind not in ANCHORS:
            raise ConfigError(f"unknown anchor detector {kind!r}; the anchors are {', '.join(ANCHORS)}")
        self.name = kind
        self.fixed_size = None
        self.backend = self
        if kind == "sift":
            self._detector = cv2.SIFT_create(nfeatures=max_keypoints or 0)
        else:
            self._detector = cv2.ORB_create(nfeatures=max_keypoints or 5000)

    def detect(self, image: np.ndarray) -> Features:
        t0 = time.perf_counter()
        grey = image if image.ndim == 2 else cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2GRAY)
        if grey.dtype != np.uint8:
            grey = np.clip(grey.astype(np.float64) * (255.0 if grey.dtype.kind == "f" else 1.0), 0, 255)
            grey = grey.astype(np.uint8)
        points, desc = self._detector.detectAndCompute(grey, None)
        n = len(points)
        keypoints = np.array([p.pt for p in points], np.float32).reshape(n, 2)
        scores = np.array([p.response for p in points], np.float32)
        if desc is None:
            desc = np.zeros((0, 128 if self.name == "sift" else 32), np.float32 if self.name == "sift" else np.uint8)
        if self.name == "orb":
            desc = np.unpackbits(desc, axis=1).astype(np.float32) * 2.0 - 1.0
        desc = desc.astype(np.float32)
        norms = np.linalg.norm(desc, axis=1, keepdims=True)
        desc = desc / np.maximum(norms, 1e-12)
        elapsed = time.perf_counter() - t0
        timings = {
            "preprocess": 0.0,
            "backend": elapsed,
            "softmax": 0.0,
            "nms": 0.0,
            "descriptors": 0.0,
            "total": elapsed,
        }
        return Features(keypoints, scores, desc, tuple(grey.shape[:2]), timings, self.name, "-", 1.0)

    def detect_placements(self, image: np.ndarray, placements: Sequence[str]) -> Dict[str, Features]:
        features = self.detect(image)
        return {p: features for p in placements}
