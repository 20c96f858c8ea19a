"""Reading images and writing results atomically (temp file in the same folder, then rename).

Imports only the standard library and numpy at import (OpenCV inside the image functions), so the Vitis AI docker
and the overlay code can use ``PathLike`` and the atomic writers."""

import contextlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from .errors import ImageError
from .pathlike import PathLike


@contextlib.contextmanager
def _opencv_quiet(cv2):
    """OpenCV's own log silenced for the duration (its logging API moved between releases)."""
    log = getattr(getattr(cv2, "utils", None), "logging", None)
    get, put = (
        (log.getLogLevel, log.setLogLevel)
        if log
        else (getattr(cv2, "getLogLevel", None), getattr(cv2, "setLogLevel", None))
    )
    if get is None or put is None:
        yield
        return
    level = get()
    put(0)  # LOG_LEVEL_SILENT
    try:
        yield
    finally:
        put(level)


def read_image(path: PathLike) -> np.ndarray:
    """The image at ``path`` as stored (grey, colour BGR/BGRA, 8 or 16 bit); ImageError if unreadable."""
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"image file {path} does not exist")
    data = np.fromfile(str(path), dtype=np.uint8)
    import cv2

    image = None
    if data.size:
        with _opencv_quiet(cv2):  # a failure gets our one-line message below, not OpenCV's log lines
            image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageError(
            f"{path} is not an image OpenCV can decode ({data.size} bytes); use PNG, JPEG, PPM/PGM, TIFF or BMP"
        )
    return image


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` so that a reader sees the old file or the whole new one; the file gets the mode
    an ordinary write would give it (0666 less the umask), not mkstemp's 0600."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=str(path.parent), prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_text_atomic(path: PathLike, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: PathLike, obj) -> Path:
    return write_text_atomic(path, json.dumps(obj, indent=2) + "\n")


def write_image_atomic(path: PathLike, image: np.ndarray) -> Path:
    """Encode ``image`` by the file's extension (PNG, JPEG, ...) and write it atomically."""
    path = Path(path)
    import cv2

    ok, encoded = cv2.imencode(path.suffix or ".png", image)
    if not ok:
        raise ImageError(f"OpenCV cannot encode an image as {path.suffix!r}; use .png or .jpg")
    return write_bytes_atomic(path, encoded.tobytes())
