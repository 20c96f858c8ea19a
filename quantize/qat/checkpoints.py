"""QAT checkpoints: the model (float weights and fix points), optimizer and loop state, written atomically."""

import io
from dataclasses import asdict
from pathlib import Path
from typing import Dict, Optional

from ...core.errors import WeightsError
from ...core.io import write_bytes_atomic
from .bits import BitSpec, parse_bits
from .config import QatConfig
from .model import build_qat_model
from .model_layout import ALL_CONVS

CHECKPOINT_KIND = "superpoint-dpu-qat"


def save_checkpoint(path, model, optimizer=None, step: int = 0, state: Optional[Dict] = None, scaler=None) -> Path:
    """The model (float weights and fix points), optimizer, fp16 GradScaler and loop state, written atomically.

    The scaler's state (its scale and growth counter) is kept so that a resumed fp16 run goes on at the scale it had
    found instead of starting again at 2^16 and skipping steps until it overflows down to it."""
    import torch

    payload = {
        "kind": CHECKPOINT_KIND,
        "bits": model.spec.text,
        "shapes": model.shapes,
        "affines": model.affine_names,
        "fix_points": model.fix_points(),
        "model": model.state_dict(),
        "step": step,
        "state": state or {},
    }
    if optimizer is not None:
        payload["optimizer"] = optimizer.state_dict()
    if scaler is not None:
        payload["scaler"] = scaler.state_dict()
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    return write_bytes_atomic(path, buffer.getvalue())


def read_checkpoint(path) -> Dict:
    """A QAT checkpoint's contents; WeightsError if the file is not one (e.g. plain weights of another model)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"QAT checkpoint {path} does not exist")
    try:
        payload = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:
        raise WeightsError(f"{path} is not a readable QAT checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(payload, dict) or payload.get("kind") != CHECKPOINT_KIND:
        keys = list(payload)[:5] if isinstance(payload, dict) else type(payload).__name__
        raise WeightsError(
            f"{path} is not a superpoint-dpu QAT checkpoint (found {keys}); pass a checkpoint "
            f"written by `superpoint-dpu qat` (OUT/checkpoint.pt)"
        )
    missing = [name for name in ALL_CONVS if name not in payload.get("shapes", {})]
    if missing:
        raise WeightsError(f"{path} is a checkpoint of another model: no convs {missing[:4]}")
    return payload


def load_qat_model(path, spec: Optional[BitSpec] = None):
    """(model, checkpoint) from a QAT checkpoint, with its own bit widths unless ``spec`` is given."""
    payload = read_checkpoint(path)
    spec = spec or parse_bits(payload["bits"])
    model = build_qat_model(payload["shapes"], payload["affines"], spec, payload["fix_points"])
    state = payload["model"]
    if spec.text != payload["bits"]:  # another bit width: keep the float weights, not the fix points
        state = {k: v for k, v in state.items() if not k.endswith("fix_point")}
    try:
        model.load_state_dict(state, strict=spec.text == payload["bits"])
    except RuntimeError as exc:
        raise WeightsError(f"{path} does not fit the SuperPoint QAT model: {exc}") from exc
    return model, payload


RUN_ONLY = ("steps", "checkpoint_every", "device", "amp")  # may change when a run is resumed
# settings whose default changed: what a checkpoint written before the setting existed trained with
BEFORE_SETTING = {"lr_schedule": "constant"}


def _same_run(saved: Dict, current: Dict) -> bool:
    """Whether a checkpoint's config is the current run's, up to how long and where it runs.

    A setting the checkpoint lacks (it was written before the setting existed) counts as what the training did
    before it existed: ``BEFORE_SETTING``, else its default.
    """
    defaults = {**asdict(QatConfig()), **BEFORE_SETTING}
    saved = {**{k: defaults[k] for k in current if k not in saved and k in defaults}, **saved}
    return {k: v for k, v in saved.items() if k not in RUN_ONLY} == {
        k: v for k, v in current.items() if k not in RUN_ONLY
    }
