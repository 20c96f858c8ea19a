"""Calibration images: a folder of pictures, sampled reproducibly, preprocessed by the one
runtime preprocessing at a chosen input size, served through an onnxruntime-style data reader.

The reader is the seam between data and quantiser (as in onnxruntime's quantisation tools):
amd-quark, the fidelity report and the Vitis AI scripts all consume the same images.
"""

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from tqdm import tqdm

from ..core.errors import ImageError, SuperPointDpuError
from ..core.io import read_image
from ..runtime.preprocess import fit_to_size, preprocess

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")


class CalibrationError(SuperPointDpuError):
    """No usable calibration images."""


@dataclass
class CalibrationSet:
    """Preprocessed images [N, H, W] float32 in [0, 1], their files, and the files skipped (with why)."""

    images: np.ndarray
    paths: List[str]
    skipped: List[Tuple[str, str]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.images)


def list_images(folder, recursive: bool = True) -> List[Path]:
    """Image files under ``folder`` (by extension), sorted."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"calibration folder {folder} does not exist or is not a folder")
    pattern = "**/*" if recursive else "*"
    return sorted(p for p in folder.glob(pattern) if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def load_calibration_set(
    folders,
    height: int,
    width: int,
    num_images: Optional[int] = None,
    seed: int = 0,
    exclude: Sequence = (),
    progress: bool = True,
) -> CalibrationSet:
    """Up to ``num_images`` images sampled (seeded) from ``folders``, fitted to HxW and preprocessed.

    Unreadable files are skipped and reported; CalibrationError if none is left. ``exclude``
    lists folders whose images must not be used (e.g. the evaluation pairs).
    """
    if isinstance(folders, (str, Path)):
        folders = [folders]
    excluded = [Path(e).resolve() for e in exclude]
    files = [
        p
        for f in folders
        for p in list_images(f)
        if not any(ex == p.resolve() or ex in p.resolve().parents for ex in excluded)
    ]
    if not files:
        raise CalibrationError(
            f"no image files ({', '.join(IMAGE_SUFFIXES)}) in {', '.join(map(str, folders))}; "
            f"point --images at a folder of real pictures (not the evaluation pairs)"
        )
    rng = np.random.default_rng(seed)
    if num_images is not None and num_images < len(files):
        files = [files[i] for i in sorted(rng.choice(len(files), size=num_images, replace=False))]
    images, used, skipped = [], [], []
    for path in tqdm(files, desc="calibration images", unit="img", disable=not progress):
        try:
            fitted, _ = fit_to_size(read_image(path), height, width)
            images.append(preprocess(fitted).image)
            used.append(str(path))
        except ImageError as exc:
            skipped.append((str(path), str(exc)))
    if not images:
        raise CalibrationError(
            f"none of the {len(files)} calibration files could be read; first problem: {skipped[0][1]}"
        )
    return CalibrationSet(np.stack(images), used, skipped)


class CalibrationReader:
    """onnxruntime-style data reader: ``get_next()`` -> {input_name: [1, 1, H, W] float32} or None.

    Works wherever an ``onnxruntime.quantization.CalibrationDataReader`` is expected (duck typed:
    ``get_next`` and ``rewind``), so amd-quark and onnxruntime's own tools can use it.
    """

    def __init__(self, calibration: CalibrationSet, input_name: str = "image"):
        self.calibration = calibration
        self.input_name = input_name
        self._next = 0

    def get_next(self) -> Optional[Dict[str, np.ndarray]]:
        if self._next >= len(self.calibration):
            return None
        image = self.calibration.images[self._next]
        self._next += 1
        return {self.input_name: image[None, None].astype(np.float32)}

    def rewind(self) -> None:
        self._next = 0

    def __len__(self) -> int:
        return len(self.calibration)

    def __iter__(self):
        self.rewind()
        while True:
            item = self.get_next()
            if item is None:
                return
            yield item
