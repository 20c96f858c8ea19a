"""Image pairs with ground-truth homographies in the HPatches layout: SEQ/1.ext ... k.ext, H_1_k.

Reads the real HPatches release unchanged and ``shared/data/homography``. Two input modes:
``native`` (the image as it is; the pipeline crops to multiples of 8 and keeps the offset, so H
needs no change) and ``fit`` (resize to cover HxW with the aspect ratio kept, centre crop; H is
adapted to H' = T2 H T1^-1).
"""

import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, List, Optional, Tuple

import numpy as np

from ..core.errors import SuperPointDpuError
from ..core.fixed_point import float2fix
from ..core.io import read_image
from ..runtime.preprocess import fit_to_size, to_grey_float
from .homography import read_homography

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")


@dataclass
class HomographyPair:
    """Two images and H with x2 ~ H x1, after the chosen resize mode."""

    name: str
    image1: np.ndarray
    image2: np.ndarray
    h: np.ndarray

    @property
    def sequence(self) -> str:
        """The sequence folder ("v_graffiti"; HPatches prefixes i_ illumination, v_ viewpoint)."""
        return self.name.rsplit("/", 1)[0]


def _image(folder: Path, stem: str) -> Optional[Path]:
    for suffix in IMAGE_SUFFIXES:
        if (folder / (stem + suffix)).is_file():
            return folder / (stem + suffix)
    return None


def list_pairs(root) -> List[Tuple[str, Path, Path, Path]]:
    """(name, image 1, image k, H_1_k) for every sequence folder under ``root`` (or ``root`` itself)."""
    root = Path(root)
    if not root.is_dir():
        raise SuperPointDpuError(f"pairs folder {root} does not exist")
    folders = [root] if _image(root, "1") else sorted(p for p in root.iterdir() if p.is_dir())
    pairs = []
    for folder in folders:
        first = _image(folder, "1")
        if first is None:
            continue
        for h_file in sorted(
            folder.glob("H_1_*"), key=lambda p: int(p.name.split("_")[-1]) if p.name.split("_")[-1].isdigit() else 0
        ):
            k = h_file.name.split("_")[-1]
            other = _image(folder, k)
            if other is not None:
                pairs.append((f"{folder.name}/1-{k}", first, other, h_file))
    if not pairs:
        raise SuperPointDpuError(f"no HPatches-style pairs (SEQ/1.*, SEQ/k.*, SEQ/H_1_k) under {root}")
    return pairs


def load_pair(entry: Tuple[str, Path, Path, Path], size: Optional[Tuple[int, int]] = None) -> HomographyPair:
    """One pair of ``list_pairs``; with ``size`` (H, W) both images are fitted to it and H adapted
    (H' = T2 H T1^-1), without it (``native``) the images and H are as stored."""
    name, p1, p2, h_file = entry
    im1, im2, h = read_image(p1), read_image(p2), read_homography(h_file)
    if size is not None:
        im1, t1 = fit_to_size(im1, *size)
        im2, t2 = fit_to_size(im2, *size)
        h = t2 @ h @ np.linalg.inv(t1)
    return HomographyPair(name, im1, im2, h / h[2, 2])


def grey_level_noise(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``image`` with every value moved by -1, 0 or +1 grey level (of 255 for float images), clipped: a change
    that should not matter, for measuring the pair metrics' own jitter (their noise floor)."""
    step = rng.integers(-1, 2, image.shape)
    if np.issubdtype(image.dtype, np.integer):
        info = np.iinfo(image.dtype)
        return np.clip(image.astype(np.int64) + step, info.min, info.max).astype(image.dtype)
    return np.clip(image + step / 255.0, 0.0, 1.0).astype(image.dtype)


def noisy_pair(pair: HomographyPair, seed: int) -> HomographyPair:
    """``pair`` with both images moved by ``grey_level_noise``, seeded by ``seed`` and each image's own bytes: the
    same image gets the same noise wherever it appears (a reference view shared by sequences, a resumed run)."""

    def noisy(image: np.ndarray) -> np.ndarray:
        return grey_level_noise(image, np.random.default_rng([seed, zlib.crc32(image.tobytes())]))

    return HomographyPair(pair.name, noisy(pair.image1), noisy(pair.image2), pair.h)


def input_grid_pair(pair: HomographyPair, fix_point: int) -> HomographyPair:
    """``pair`` with both images as grey float on the DPU's int8 input grid at ``fix_point``: rounded half up to
    steps of 2**-fix_point and clamped to the int8 codes, as the INT8 model's input. A float model run on them
    sees that model's input quantisation and nothing else (``fidelity --stages`` measures the same stage on
    keypoints; this measures it on the pair metrics)."""

    def on_grid(image: np.ndarray) -> np.ndarray:
        codes = float2fix(to_grey_float(image), fix_point, 8, "DPU_ROUND")
        return codes.astype(np.float32) * np.float32(2.0**-fix_point)

    return HomographyPair(pair.name, on_grid(pair.image1), on_grid(pair.image2), pair.h)


def load_pairs(root, size: Optional[Tuple[int, int]] = None) -> Iterator[HomographyPair]:
    """The pairs under ``root``; with ``size`` (H, W) each image is fitted to it and H adapted."""
    for entry in list_pairs(root):
        yield load_pair(entry, size)
