"""The training loop (``train``): resumable, checkpointed every ``checkpoint_every`` steps, shift limits enforced after
every optimiser step; on one process or on the ranks torchrun starts (quantize/qat/distributed.py); the forward pass
in mixed precision with ``amp`` (quantize/qat/losses.student)."""

import math
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ...core.errors import ConfigError
from . import distributed
from .bits import parse_bits
from .checkpoints import _same_run, load_qat_model, read_checkpoint, save_checkpoint
from .config import QatConfig, QatResult
from .init import qat_from_float
from .losses import make_batch, qat_losses
from .model import unclip_biases


def lr_factor(config: QatConfig, step: int) -> float:
    """The multiplier of both learning rates at ``step`` (0-based) of ``config.steps``.

    "cosine" (the default) anneals from 1 to 0 over the run, so the last steps barely move the weights or the fix
    points: the fidelity run of the shipped INT8 model ends at a lower loss with it than with "constant" on the
    same batches, and keeps more of FP32's points (docs/HELD_OUT.md); INT4 at "constant" collapsed (docs/QAT.md).
    A resumed run with a larger ``steps`` stretches the cosine, so the learning rate rises again.
    """
    if config.lr_schedule == "constant" or config.steps <= 0:
        return 1.0
    return 0.5 * (1.0 + math.cos(math.pi * min(step, config.steps) / config.steps))


def grad_scaler(config: QatConfig, device):
    """A GradScaler for ``amp`` fp16, whose small gradients would underflow unscaled; None otherwise."""
    import torch

    return torch.amp.GradScaler(device.type) if config.amp == "fp16" else None


def backward_step(total, optimizer, scaler=None) -> None:
    """Backpropagate ``total`` and step ``optimizer``. With a ``scaler`` the gradients are scaled, and a step whose
    gradients overflowed is skipped and the scale lowered."""
    if scaler is None:
        total.backward()
        optimizer.step()
        return
    scaler.scale(total).backward()
    scaler.step(optimizer)
    scaler.update()


def _set_lr(optimizer, config: QatConfig, step: int) -> float:
    factor = lr_factor(config, step)
    for group, base in zip(optimizer.param_groups, (config.lr, config.fix_point_lr)):
        group["lr"] = base * factor
    return factor


def _optimizer(model, config: QatConfig):
    import torch

    fix = {id(p) for p in model.fix_point_parameters()}
    weights = [p for p in model.parameters() if id(p) not in fix]
    return torch.optim.Adam(
        [{"params": weights, "lr": config.lr}, {"params": model.fix_point_parameters(), "lr": config.fix_point_lr}]
    )


def step_batch(images: np.ndarray, labels, step: int, config: QatConfig, ranks, warp) -> dict:
    """This rank's share of the global batch of ``step``: its images and their warps depend on the step alone."""
    indices = distributed.shard(len(images), config.batch, step, config.seed, ranks)
    rngs = [distributed.warp_rng(config.seed, step, slot) for slot in distributed.slots(config.batch, ranks)]
    return make_batch(images, labels, indices, rngs, warp, crop=config.size, photometric=config.photometric)


def train(
    images: np.ndarray, labels, out_dir, config: QatConfig = QatConfig(), weights=None, init=None, progress: bool = True
) -> QatResult:
    """QAT on preprocessed ``images`` [N, H, W] with their ``labels`` (quantize/labels.Label list; the
    "fidelity" objective needs none and ignores them).

    Starts from the float ``weights`` (default weights) or from the QAT checkpoint ``init`` (its
    float weights; fix points recalibrated for ``config.bits``); resumes from OUT/checkpoint.pt when
    it was written with the same configuration. Checkpoints every ``checkpoint_every`` steps.
    """
    import torch
    from tqdm import tqdm

    from ...models.deployable import deployable
    from ...models.weights import load_superpoint
    from ..labels import AdaptationConfig

    if len(images) == 0:
        raise ConfigError("QAT needs at least one training image")
    if config.objective == "fidelity":
        labels = None
    elif labels is None or len(labels) != len(images):
        count = "no" if labels is None else len(labels)
        raise ConfigError(f"{len(images)} images but {count} labels; make the labels for these images")
    if tuple(images.shape[1:]) != tuple(config.image_size):
        raise ConfigError(
            f"the training images are {images.shape[1]}x{images.shape[2]}, the config says "
            f"{config.image_size[0]}x{config.image_size[1]}"
        )
    if config.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was asked for but PyTorch sees no CUDA GPU; use --device cpu")
    ranks = distributed.ranks_from_env()
    if config.batch % ranks.world:
        raise ConfigError(f"--batch {config.batch} does not divide among {ranks.world} ranks; make it a multiple")
    device = torch.device(distributed.init(ranks, config.device))
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # every step has the same shapes: time each conv's algorithms once
    torch.manual_seed(config.seed)
    out_dir = Path(out_dir)
    checkpoint = out_dir / "checkpoint.pt"
    spec = parse_bits(config.bits)
    net, _ = load_superpoint(weights)
    teacher = deployable(net).to(device).eval()
    rng = np.random.default_rng(config.seed)
    calib = images[rng.choice(len(images), size=min(config.calibration_images, len(images)), replace=False)]
    start, history, moves = 0, [], {}  # each distinct move once, in the order first made
    state = {"config": asdict(config)}
    resume = read_checkpoint(checkpoint) if checkpoint.is_file() else None
    if resume is not None and _same_run(resume["state"].get("config", {}), state["config"]):
        model, payload = load_qat_model(checkpoint)
        start, history = payload["step"], payload["state"].get("history", [])
        if start > config.steps:
            raise ConfigError(
                f"{checkpoint} holds {start} steps, more than the {config.steps} asked for; ask for at least "
                f"{start} (--steps), or train into another --out"
            )
    else:
        if init is not None:
            source, _ = load_qat_model(init, spec)
            float_form = _float_form(source, teacher)
        else:
            float_form = teacher
        model = qat_from_float(float_form, spec, calib)
        payload = None
    model = model.to(device).train()
    if config.bias_fix_points == "unclipped":
        moves.update(dict.fromkeys(unclip_biases(model) + model.enforce_dpu_limits()))
    net = model
    if ranks.distributed:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    optimizer = _optimizer(model, config)
    if payload is not None and "optimizer" in payload:
        optimizer.load_state_dict(payload["optimizer"])
    warp = AdaptationConfig(**config.warp)
    t0 = time.perf_counter()
    bar = tqdm(
        range(start, config.steps),
        desc=f"QAT int{spec.text}",
        unit="step",
        disable=not progress or not ranks.main,
        initial=start,
        total=config.steps,
    )
    scaler = grad_scaler(config, device)
    if scaler is not None and payload is not None and "scaler" in payload:  # not when resumed from another amp
        scaler.load_state_dict(payload["scaler"])
    warm = None  # when this run's first step ended: CUDA and cuDNN warm up in it
    for step in bar:
        terms = qat_losses(net, teacher, step_batch(images, labels, step, config, ranks, warp), config, device)
        optimizer.zero_grad()
        factor = _set_lr(optimizer, config, step)
        backward_step(terms["total"], optimizer, scaler)
        if config.bias_fix_points == "unclipped":
            moves.update(dict.fromkeys(unclip_biases(model)))
        moves.update(dict.fromkeys(model.enforce_dpu_limits()))
        distributed.check_in_sync(model, ranks)
        row = {k: float(distributed.mean_over_ranks(v.detach(), ranks)) for k, v in terms.items()}
        history.append(row)
        bar.set_postfix({**{k: f"{v:.3f}" for k, v in row.items()}, "lr": f"{config.lr * factor:.1e}"})
        done = step + 1
        if ranks.main and (done % config.checkpoint_every == 0 or done == config.steps):
            save_checkpoint(checkpoint, model, optimizer, done, {**state, "history": history}, scaler)
        if step == start:
            warm = time.perf_counter()
    if ranks.main and start == config.steps:
        save_checkpoint(checkpoint, model, optimizer, config.steps, {**state, "history": history}, scaler)
    end = time.perf_counter()
    step_seconds = (end - warm) / (config.steps - start - 1) if config.steps - start >= 2 else None
    distributed.barrier(ranks)
    return QatResult(
        str(checkpoint), config.steps, end - t0, history, model.fix_points(), list(moves), step_seconds=step_seconds
    )


def _float_form(qat_model, like):
    """A float deployable network with the float weights of ``qat_model`` (same structure as ``like``)."""
    import copy

    import torch

    source = copy.deepcopy(like)
    with torch.no_grad():
        for name in source.convs:
            source.convs[name].weight.copy_(qat_model.convs[name].weight)
            source.convs[name].bias.copy_(qat_model.convs[name].bias)
        for name in source.adds:
            source.adds[name].weight.copy_(qat_model.affines[name].weight)
            source.adds[name].bias.copy_(qat_model.affines[name].bias)
    return source


def format_result(result: QatResult) -> str:
    first = result.losses[0] if result.losses else {}
    last = result.losses[-1] if result.losses else {}
    lines = [f"QAT checkpoint {result.checkpoint}: {result.steps} steps, {result.seconds:.0f} s this run"]
    if result.step_seconds is not None:
        lines[0] += f" ({result.step_seconds:.3f} s a step after the first)"
    if first:
        lines.append("loss " + ", ".join(f"{k} {first[k]:.3f} -> {last[k]:.3f}" for k in first))
    lines.append(
        f"{len(result.fix_points)} quantised tensors; fix points of the outputs: semi "
        f"{result.fix_points.get('semi')}, desc {result.fix_points.get('desc')}"
    )
    for m in sorted(result.shift_moves)[:10]:
        lines.append(f"{'bias held unclipped' if m.endswith('(unclipped)') else 'DPU shift limit'}: {m}")
    return "\n".join(lines)
