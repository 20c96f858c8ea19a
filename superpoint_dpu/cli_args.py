"""Argument types of the ``superpoint-dpu`` command: each checks one value when the command line is parsed, so that
bad input ends in argparse's one-line error naming the flag (exit 2) before any work starts."""

import argparse
from pathlib import Path
from typing import Callable, Optional, Sequence

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")


def int_at_least(low: int) -> Callable[[str], int]:
    """An integer >= ``low``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


def side(text: str) -> int:
    """An image height or width: a positive multiple of 8."""
    value = int_at_least(8)(text)
    if value % 8:
        raise argparse.ArgumentTypeError(f"must be a multiple of 8 (the network's cell), got {value}")
    return value


def size(text: str):
    """HxW, each a positive multiple of 8."""
    parts = text.lower().split("x")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected HxW such as 480x640, got {text!r}")
    return side(parts[0]), side(parts[1])


def input_file(text: str) -> Path:
    """An existing file (a folder is refused with its own message)."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} is a folder, not a file")
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{path} does not exist")
    return path


def weights_file(text: str):
    """An existing weights file, or the name of weights the project knows (core/artifacts.weights_name)."""
    from .core.artifacts import weights_name

    return weights_name(text) or input_file(text)


def input_folder(text: str) -> Path:
    """An existing folder."""
    path = Path(text)
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} is not a folder" if path.exists() else f"{path} does not exist")
    return path


def output_file(suffixes: Optional[Sequence[str]] = None) -> Callable[[str], Path]:
    """A file to write: its folder must exist (nothing is created silently), it must not be a folder, and its
    suffix must be one of ``suffixes`` when given."""

    def parse(text: str) -> Path:
        path = Path(text)
        if path.is_dir():
            raise argparse.ArgumentTypeError(f"{path} is a folder; give a file name")
        parent = path.parent if str(path.parent) else Path(".")
        if not parent.is_dir():
            raise argparse.ArgumentTypeError(f"the folder {parent} does not exist; create it first")
        if suffixes is not None and path.suffix.lower() not in suffixes:
            raise argparse.ArgumentTypeError(
                f"{path.name} does not end in one of {', '.join(suffixes)}, the formats this writes"
            )
        return path

    parse.__name__ = "output file"
    return parse


json_file = output_file((".json",))
image_file = output_file(IMAGE_SUFFIXES)
onnx_file = output_file((".onnx",))


def probability(text: str) -> float:
    """A number strictly between 0 and 1 (a detection threshold)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must lie strictly between 0 and 1, got {value:g}")
    return value


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Appends "(default: X)" to an option's help unless the help already names its default."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS) or not action.option_strings:
            return text
        default = " ".join(map(str, action.default)) if isinstance(action.default, (list, tuple)) else action.default
        return f"{text} (default: {default})"
