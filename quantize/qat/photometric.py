"""Photometric augmentation of training images: SuperPoint's own primitives (brightness, contrast, Gaussian and
speckle noise, a smooth shade, motion blur), each view drawn independently.

The ranges are those of SuperPoint's training on MS-COCO (DeTone et al. 2018, as configured in the public
rpautrat/SuperPoint reimplementation): brightness +-50 grey levels, contrast 0.5-1.5, noise sigma up to 10,
speckle up to 0.35 % of the pixels, shade transparency -0.5..0.8, motion blur up to 3 px. Points do not move, so
labels and warps stay valid. In QAT (objective "fidelity") the teacher sees the same augmented view as the student,
so the student learns to follow FP32 over lighting and exposure, not only over geometry.
"""

from typing import Dict

import numpy as np

DEFAULT = {
    "brightness": 50.0 / 255.0,
    "contrast": (0.5, 1.5),
    "noise_sigma": 10.0 / 255.0,
    "speckle": 0.0035,
    "shade": (-0.5, 0.8),
    "motion_blur": 3,
}


def augment(image: np.ndarray, rng: np.random.Generator, ranges: Dict = DEFAULT) -> np.ndarray:
    """A photometrically changed copy of the float32 [H, W] ``image`` in [0, 1], clipped to [0, 1]."""
    import cv2

    x = image.astype(np.float32, copy=True)
    x += np.float32(rng.uniform(-ranges["brightness"], ranges["brightness"]))
    mean = np.float32(x.mean())
    x = (x - mean) * np.float32(rng.uniform(*ranges["contrast"])) + mean
    x = _shade(x, rng, ranges["shade"])
    x += rng.normal(0.0, rng.uniform(0.0, ranges["noise_sigma"]), size=x.shape).astype(np.float32)
    flips = rng.uniform(size=x.shape) < rng.uniform(0.0, ranges["speckle"])
    x[flips] = rng.integers(0, 2, size=int(flips.sum())).astype(np.float32)
    size = int(rng.integers(0, ranges["motion_blur"] + 1))
    if size >= 2:
        kernel = np.zeros((size, size), np.float32)
        angle = rng.integers(0, 4)
        if angle == 0:
            kernel[size // 2, :] = 1.0
        elif angle == 1:
            kernel[:, size // 2] = 1.0
        elif angle == 2:
            kernel[np.arange(size), np.arange(size)] = 1.0
        else:
            kernel[np.arange(size), np.arange(size)[::-1]] = 1.0
        x = cv2.filter2D(x, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT)
    return np.clip(x, 0.0, 1.0).astype(np.float32)


def _shade(x: np.ndarray, rng: np.random.Generator, transparency) -> np.ndarray:
    """Multiply by 1 - t * mask, the mask a few blurred ellipses (lighter for t < 0, darker for t > 0)."""
    import cv2

    height, width = x.shape
    mask = np.zeros((height, width), np.uint8)
    for _ in range(int(rng.integers(1, 6))):
        axes = (
            int(rng.integers(width // 16 + 1, width // 3 + 2)),
            int(rng.integers(height // 16 + 1, height // 3 + 2)),
        )
        centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        cv2.ellipse(mask, centre, axes, float(rng.uniform(0, 180)), 0, 360, 255, -1)
    kernel = 2 * (max(height, width) // 8) + 1
    smooth = cv2.GaussianBlur(mask.astype(np.float32) / 255.0, (kernel, kernel), 0)
    return x * (1.0 - np.float32(rng.uniform(*transparency)) * smooth)
