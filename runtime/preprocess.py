"""The one preprocessing: any image -> grey float32 in [0, 1], centre-cropped to multiples of 8.

Cropping (not padding) is used: padding would add an artificial edge that the detector fires on.
The crop is centred and its offset is kept, so keypoints can be returned in the caller's pixel
frame. Backends with an int8 input get the image quantised by ``quantize_input`` (DPU rounding).
"""

from dataclasses import dataclass
from typing import Optional, Tuple, Union

import cv2
import numpy as np

from ..core.contract import CELL
from ..core.errors import ImageError
from ..core.fixed_point import float2fix
from ..core.io import PathLike, read_image

MIN_SIDE = 16


@dataclass(frozen=True)
class Preprocessed:
    """The network input [H, W] float32 in [0, 1] and where it sits in the caller's image."""

    image: np.ndarray
    offset: Tuple[int, int]
    source_size: Tuple[int, int]

    @property
    def size(self) -> Tuple[int, int]:
        return self.image.shape[0], self.image.shape[1]


def to_grey_float(image: np.ndarray) -> np.ndarray:
    """Grey float32 in [0, 1] from grey/BGR/BGRA uint8, uint16 or float-in-[0, 1] arrays."""
    if not isinstance(image, np.ndarray):
        raise ImageError(f"expected a numpy array or an image path, got {type(image).__name__}")
    if image.size == 0:
        raise ImageError(f"the image is empty (shape {image.shape})")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] in (3, 4):
        if image.dtype not in (np.uint8, np.uint16, np.float32):
            image = image.astype(np.float32)
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        image = cv2.cvtColor(np.ascontiguousarray(image), code)
    if image.ndim != 2:
        raise ImageError(f"expected a grey (H, W) or colour (H, W, 3|4) image, got shape {image.shape}")
    if image.dtype == np.uint8:
        return image.astype(np.float32) * np.float32(1.0 / 255.0)
    if image.dtype == np.uint16:
        return image.astype(np.float32) * np.float32(1.0 / 65535.0)
    if image.dtype in (np.float32, np.float64):
        if not np.all(np.isfinite(image)) or image.min() < 0.0 or image.max() > 1.0:
            raise ImageError(
                f"a float image must hold finite values in [0, 1], got range "
                f"[{np.nanmin(image):.4g}, {np.nanmax(image):.4g}]; scale it or pass uint8/uint16"
            )
        return image.astype(np.float32)
    raise ImageError(f"unsupported image dtype {image.dtype}; use uint8, uint16 or float in [0, 1]")


def crop_window(height: int, width: int, size: Optional[Tuple[int, int]] = None) -> Tuple[int, int, int, int]:
    """(y0, x0, h, w) of the centred crop to ``size`` (default: the largest multiples of 8)."""
    if height < MIN_SIDE or width < MIN_SIDE:
        raise ImageError(
            f"the image is {height}x{width} pixels (HxW); SuperPoint needs at least "
            f"{MIN_SIDE}x{MIN_SIDE} (two 8-pixel cells per side)"
        )
    h, w = size if size is not None else (height - height % CELL, width - width % CELL)
    if h % CELL or w % CELL:
        raise ImageError(f"the network input size {h}x{w} must be a multiple of {CELL} on both sides")
    if h > height or w > width:
        raise ImageError(
            f"the image is {height}x{width} (HxW) but the model needs {h}x{w}; use a larger image, "
            f"resize it, or use a model exported for this size (superpoint-dpu export --height/--width)"
        )
    return (height - h) // 2, (width - w) // 2, h, w


def preprocess(image: Union[np.ndarray, PathLike], size: Optional[Tuple[int, int]] = None) -> Preprocessed:
    """Grey [0, 1] float32 network input, centre-cropped to ``size`` or to multiples of 8."""
    if not isinstance(image, np.ndarray):
        image = read_image(image)
    grey = to_grey_float(image)
    y0, x0, h, w = crop_window(grey.shape[0], grey.shape[1], size)
    crop = np.ascontiguousarray(grey[y0 : y0 + h, x0 : x0 + w])
    return Preprocessed(crop, (x0, y0), (grey.shape[0], grey.shape[1]))


def quantize_input(image: np.ndarray, fix_point: int) -> np.ndarray:
    """int8 NHWC [1, H, W, 1] as the DPU expects: q = clamp(floor(x * 2**fp + 0.5), -128, 127)."""
    q = float2fix(image.astype(np.float32, copy=False), fix_point, 8, "DPU_ROUND")
    return q.reshape(1, image.shape[0], image.shape[1], 1)


def float_input(image: np.ndarray) -> np.ndarray:
    """float32 NHWC [1, H, W, 1] for float backends."""
    return np.ascontiguousarray(image, dtype=np.float32).reshape(1, image.shape[0], image.shape[1], 1)


def fit_to_size(image: np.ndarray, height: int, width: int):
    """(image resized to cover HxW, aspect ratio kept, then centre-cropped; 3x3 T with x' = T x).

    The evaluation and calibration resize mode: T maps pixel coordinates of the original to
    the fitted image (pixel centres at integers), so a homography H becomes T2 H T1^-1.
    """
    h0, w0 = image.shape[:2]
    scale = max(height / h0, width / w0)
    new_h, new_w = max(height, int(round(h0 * scale))), max(width, int(round(w0 * scale)))
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    resized = cv2.resize(image, (new_w, new_h), interpolation=interp)
    y0, x0 = (new_h - height) // 2, (new_w - width) // 2
    sx, sy = new_w / w0, new_h / h0
    # Pixel centres at integer coordinates: x' = s (x + 0.5) - 0.5 - offset.
    t = np.array([[sx, 0, 0.5 * sx - 0.5 - x0], [0, sy, 0.5 * sy - 0.5 - y0], [0, 0, 1]])
    return np.ascontiguousarray(resized[y0 : y0 + height, x0 : x0 + width]), t
