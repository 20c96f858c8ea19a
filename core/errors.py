"""One exception hierarchy for the whole package.

Every message says what was wrong, with which value, and what to do about it.
Kept free of anything newer than Python 3.7 because ``models/`` (which the Vitis AI
2.5 docker runs) imports it.
"""


class SuperPointDpuError(Exception):
    """Base class of every error this package raises on purpose."""


class ConfigError(SuperPointDpuError, ValueError):
    """A parameter is out of its valid range."""


class ImageError(SuperPointDpuError, ValueError):
    """An input image is unreadable, of an unsupported kind, or too small."""


class WeightsError(SuperPointDpuError):
    """A weights file is missing, of an unknown format, or does not fit the network."""


class ModelError(SuperPointDpuError):
    """A model file (ONNX, ...) is not a SuperPoint raw-head model of the expected size."""


class XModelError(SuperPointDpuError):
    """A file is not a readable Vitis AI xmodel (truncated, corrupted, of another kind)."""


class BackendError(SuperPointDpuError):
    """A backend cannot run, or cannot provide what was asked of it."""


class MissingDependencyError(SuperPointDpuError, ImportError):
    """An optional dependency is not installed; the message names the extra to install."""


def require(module: str, extra: str):
    """Import ``module`` or raise MissingDependencyError naming the pip extra that brings it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingDependencyError(
            "{} is needed here but cannot be imported ({}); install it with "
            "`python -m pip install 'superpoint-dpu[{}]'`".format(module, exc, extra)
        ) from exc
