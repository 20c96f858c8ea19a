"""FP32 fine-tuning of the float weights on optical images: the QAT losses without the quantisers.

The float network (any weight layout) trains on homographic-adaptation labels (quantize/labels.py) with SuperPoint's
detector and descriptor losses, plus ``distill`` times the distillation to the weights it started from, which keeps
it near them on a small training set (``quantize/qat/losses.py``; the same batches and warps as QAT). BatchNorms keep
their running statistics (eval mode, their scale and shift train): a fine-tune on a few dozen images must not
re-estimate them. The result is a plain state dict in the layout it was loaded in, so every command reads it with
``--weights``, and a model card (``model_card.json``) with its SHA-256, data, steps and losses. One process; for
the QAT of the result, pass it as ``qat --weights``.
"""

import copy
import io
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Dict, List, Sequence

import numpy as np

from ..core.artifacts import sha256_of
from ..core.errors import ConfigError
from ..core.io import write_bytes_atomic, write_json_atomic
from .qat import distributed
from .qat.config import QatConfig
from .qat.losses import qat_losses

WEIGHTS_NAME = "superpoint_finetuned.pth"
CARD_NAME = "model_card.json"
CARD_SETTINGS = (  # the QatConfig fields a fine-tune reads
    "steps",
    "batch",
    "size",
    "image_size",
    "lr",
    "lr_schedule",
    "distill",
    "descriptor_weight",
    "positive_margin",
    "negative_margin",
    "seed",
    "device",
    "warp",
)


@dataclass
class FinetuneResult:
    """Where the weights went, their SHA-256, and the loss terms per step."""

    weights: str
    sha256: str
    steps: int
    seconds: float
    losses: List[Dict[str, float]]


def _freeze_statistics(net) -> None:
    """BatchNorms normalise with their stored statistics (their affine parameters still train)."""
    from torch import nn

    for module in net.modules():
        if isinstance(module, nn.modules.batchnorm._BatchNorm):
            module.eval()


def finetune(
    images: np.ndarray,
    labels,
    out_dir,
    config: QatConfig = QatConfig(),
    weights=None,
    sources: Sequence[str] = (),
    progress: bool = True,
) -> FinetuneResult:
    """Fine-tune the float ``weights`` (default weights) on ``images`` [N, H, W] with their ``labels``; write
    OUT/superpoint_finetuned.pth and OUT/model_card.json atomically. ``config`` is read for steps, batch, size, lr,
    lr_schedule, distill, seed, device and warp; ``sources`` (the image folders) go into the model card."""
    import torch
    from tqdm import tqdm

    from ..models.deployable import deployable
    from ..models.weights import load_superpoint
    from .labels import AdaptationConfig
    from .qat.training import lr_factor, step_batch

    if config.objective != "labels":
        raise ConfigError("fine-tuning trains on labels; the fidelity objective would only copy the start weights")
    if labels is None or len(labels) != len(images) or len(images) == 0:
        raise ConfigError(f"{len(images)} images but {0 if labels is None else len(labels)} labels; make the labels")
    if tuple(images.shape[1:]) != tuple(config.image_size):
        raise ConfigError(f"the training images are {images.shape[1:]}, the config says {config.image_size}")
    ranks = distributed.ranks_from_env()
    if ranks.distributed:
        raise ConfigError("finetune runs on one process; start it without torchrun")
    if config.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was asked for but PyTorch sees no CUDA GPU; use --device cpu")
    device = torch.device(config.device)
    torch.manual_seed(config.seed)
    net, info = load_superpoint(weights)
    teacher = deployable(net).to(device).eval()
    student = copy.deepcopy(net).float().to(device).train()
    _freeze_statistics(student)
    optimizer = torch.optim.Adam(student.parameters(), lr=config.lr)
    warp = AdaptationConfig(**config.warp)
    history: List[Dict[str, float]] = []
    t0 = time.perf_counter()
    for step in tqdm(range(config.steps), desc="fine-tune FP32", unit="step", disable=not progress):
        terms = qat_losses(student, teacher, step_batch(images, labels, step, config, ranks, warp), config, device)
        optimizer.zero_grad()
        terms["total"].backward()
        for group in optimizer.param_groups:
            group["lr"] = config.lr * lr_factor(config, step)
        optimizer.step()
        history.append({k: float(v.detach()) for k, v in terms.items()})
    seconds = time.perf_counter() - t0
    out_dir = Path(out_dir)
    buffer = io.BytesIO()
    torch.save({k: v.detach().cpu() for k, v in student.state_dict().items()}, buffer)
    path = write_bytes_atomic(out_dir / WEIGHTS_NAME, buffer.getvalue())
    digest = sha256_of(path)
    card = {
        "weights": WEIGHTS_NAME,
        "sha256": digest,
        "layout": info.layout,
        "started_from": {"path": info.path, "sha256": info.sha256},
        "data": {"images": len(images), "sources": [str(s) for s in sources], "labels": "homographic adaptation"},
        "steps": config.steps,
        "seconds": round(seconds, 1),
        "config": {k: v for k, v in asdict(config).items() if k in CARD_SETTINGS},
        "losses": {
            "first_10_steps": mean_losses(history, slice(0, 10)),
            "last_10_steps": mean_losses(history, slice(-10, None)),
        },
        "licence": "the licence of these weights follows that of the start weights and the training images",
    }
    write_json_atomic(out_dir / CARD_NAME, card)
    return FinetuneResult(str(path), digest, config.steps, seconds, history)


def mean_losses(history: List[Dict[str, float]], steps: slice) -> Dict[str, float]:
    """Each loss term's mean over ``history[steps]`` (one step's loss is too noisy to compare)."""
    rows = history[steps]
    return {k: float(np.mean([row[k] for row in rows])) for k in rows[0]} if rows else {}


def format_finetune(result: FinetuneResult, card: Path) -> str:
    first, last = mean_losses(result.losses, slice(0, 10)), mean_losses(result.losses, slice(-10, None))
    lines = [
        f"fine-tuned weights {result.weights}: {result.steps} steps, {result.seconds:.0f} s",
        f"SHA-256 {result.sha256}; model card {card}",
    ]
    if first:
        lines.append(
            "loss, mean of the first and the last 10 steps: "
            + ", ".join(f"{k} {first[k]:.3f} -> {last[k]:.3f}" for k in first)
        )
    return "\n".join(lines)
