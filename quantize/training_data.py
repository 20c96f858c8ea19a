"""Training images for QAT: folders of pictures plus, on request, the images bundled in
scikit-image's wheel, loaded at one size by the runtime's preprocessing.

The same loader as the calibration set (quantize/calibration.py) does the work, so training,
calibration and evaluation see images prepared identically; the evaluation pairs are kept out
by ``exclude``.
"""

from pathlib import Path
from typing import List, Optional, Sequence

from .calibration import CalibrationError, CalibrationSet, load_calibration_set

SKIMAGE = "skimage"


def skimage_folder() -> Path:
    """The folder of example images inside the installed scikit-image package."""
    try:
        import skimage.data
    except ImportError as exc:
        raise CalibrationError(
            f"the '{SKIMAGE}' image source needs scikit-image ({exc}); install it or name image folders only"
        ) from exc
    return Path(skimage.data.__file__).parent


def resolve_folders(folders: Sequence) -> List[Path]:
    """Folders with the token ``skimage`` replaced by scikit-image's image folder."""
    return [skimage_folder() if str(f) == SKIMAGE else Path(f) for f in folders]


def load_training_images(
    folders: Sequence,
    height: int,
    width: int,
    num_images: Optional[int] = None,
    seed: int = 0,
    exclude: Sequence = (),
    progress: bool = True,
) -> CalibrationSet:
    """Preprocessed training images [N, H, W] in [0, 1] from ``folders`` (``skimage`` allowed).

    Unreadable files are skipped (and listed); CalibrationError names the folders if none is usable.
    """
    if not folders:
        raise CalibrationError("no training image folders given; pass --images DIR (and/or 'skimage')")
    exclude = list(exclude)
    if any(str(f) == SKIMAGE for f in folders):
        # scikit-image's multi-page TIFFs decode to uninitialised data in OpenCV (a different array each
        # run), which would make the image list change between runs: use its PNG/JPEG pictures only.
        exclude += [p for p in skimage_folder().iterdir() if p.suffix.lower() in (".tif", ".tiff")]
    return load_calibration_set(
        resolve_folders(folders), height, width, num_images=num_images, seed=seed, exclude=exclude, progress=progress
    )
