"""The INT8 model ``--backend int8`` runs when no ``--model`` is given: one rule for every command and notebook.

For the shipped ``optical`` weights it is the shipped QAT model (core/artifacts.PROJECT_INT8_MODELS; model card
data/weights/superpoint_optical_qat_int8_480x640.json): of the recipes measured on the held-out pairs it keeps the
most of FP32 (docs/HELD_OUT.md), and a user gets it without the hour of CPU training it took. It is copied into
the artifact cache once and re-targeted there to the size asked for (quantize/resize.py: same fix points, exact).
For any other weights it is the PTQ default recipe, quantised once on the bundled TUM frames
(quantize/ptq.cached_int8_model).
"""

from pathlib import Path
from typing import Optional

from ..core.artifacts import artifact_path, cache_key, project_int8_model, sha256_of
from ..core.io import write_bytes_atomic


def shipped_int8_model(weights) -> Optional[Path]:
    """The shipped INT8 model made from ``weights`` (a path, a name or None for the default), or None."""
    from ..models.weights import resolve_weights

    path, _ = resolve_weights(weights)
    return project_int8_model(sha256_of(path))


def default_int8_model(weights, height: int, width: int, progress: bool = True) -> Path:
    """The INT8 QDQ model of ``weights`` at HxW: the shipped QAT model where there is one, else PTQ's."""
    from .ptq import cached_int8_model
    from .resize import resize_model

    shipped = shipped_int8_model(weights)
    if shipped is None:
        return cached_int8_model(weights, height, width, progress)
    digest = sha256_of(shipped)
    copy = artifact_path("int8", cache_key(digest, "shipped"), shipped.name)
    if not copy.is_file() or sha256_of(copy) != digest:
        copy.parent.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(copy, shipped.read_bytes())
    return resize_model(copy, height, width)
