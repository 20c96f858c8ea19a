"""Initialisation: a QAT model from the float deployable, with MSE-optimal fix points from real images."""

from typing import Dict, List

import numpy as np

from ...core.fixed_point import mse_fix_point
from .bits import BitSpec
from .model import build_qat_model
from .model_layout import ALL_CONVS, HEAD_OUTPUT


def best_fix_point(values, bits: int, signed: bool, mode: str) -> int:
    """The MSE-optimal fix point (core/fixed_point.py's ``mse_fix_point``) of a torch tensor."""
    return mse_fix_point(values.detach().double().cpu().numpy(), bits, signed, mode)


def _interior(t, ring: int = 1):
    """The H/8 maps without their border ring of cells (zero padding makes them outliers; quantize/outliers.py)."""
    return t[..., ring : t.shape[-2] - ring, ring : t.shape[-1] - ring] if min(t.shape[-2:]) > 2 * ring + 1 else t


def initial_fix_points(source, images: np.ndarray, spec: BitSpec) -> Dict[str, int]:
    """MSE-optimal fix points of the float deployable ``source`` on ``images`` [N, H, W] for ``spec``."""
    import torch

    fps = {"input": 7}  # [0, 1] at 2**-7: 1.0 saturates to 127/128, as amd-quark's XINT8 chooses
    captured: Dict[str, list] = {}
    hooks = []

    def keep(name):
        def hook(module, inputs, output):
            captured.setdefault(name, []).append(output.detach())

        return hook

    for name in ALL_CONVS:
        out = HEAD_OUTPUT.get(name, f"{name}.pre")
        hooks.append(source.convs[name].register_forward_hook(keep(out)))
        if name in source.adds:
            hooks.append(source.adds[name].register_forward_hook(keep(f"{name}.affine.act")))
    device = next(source.parameters()).device  # train() hands over the teacher, on the training device
    try:
        with torch.no_grad():
            for image in images:
                source(torch.from_numpy(np.ascontiguousarray(image, np.float32))[None, None].to(device))
    finally:
        for h in hooks:
            h.remove()
    coarse = images.shape[1] // 8
    for name in ALL_CONVS:
        bits = spec.bits[name]
        conv = source.convs[name]
        fps[f"{name}.weight"] = best_fix_point(conv.weight, bits, True, "STD_ROUND")
        fps[f"{name}.bias"] = best_fix_point(conv.bias, 8, True, "STD_ROUND")
        key = HEAD_OUTPUT.get(name, f"{name}.pre")
        acts = [torch.relu(a) if key.endswith(".pre") else a for a in captured[key]]
        acts = [_interior(a) if a.shape[-2] == coarse else a for a in acts]
        fps[HEAD_OUTPUT.get(name, f"{name}.act")] = best_fix_point(
            torch.cat([a.flatten() for a in acts]), bits, spec.dpu or key in ("semi", "desc"), "DPU_ROUND"
        )
        if name in source.adds:
            add = source.adds[name]
            fps[f"{name}.affine.weight"] = best_fix_point(add.weight, bits, True, "STD_ROUND")
            fps[f"{name}.affine.bias"] = best_fix_point(add.bias, 8, True, "STD_ROUND")
            acts = [_interior(a) if a.shape[-2] == coarse else a for a in captured[f"{name}.affine.act"]]
            fps[f"{name}.affine.act"] = best_fix_point(torch.cat([a.flatten() for a in acts]), bits, True, "DPU_ROUND")
    return fps


def conv_shapes(source) -> Dict[str, List[int]]:
    return {name: [int(c.out_channels), int(c.in_channels), int(c.kernel_size[0])] for name, c in source.convs.items()}


def qat_from_float(source, spec: BitSpec, images: np.ndarray):
    """A QAT model with the float weights of the deployable ``source`` and fix points calibrated on ``images``."""
    import torch

    fps = initial_fix_points(source, images, spec)
    model = build_qat_model(conv_shapes(source), list(source.adds.keys()), spec, fps)
    with torch.no_grad():
        for name, conv in source.convs.items():
            model.convs[name].weight.copy_(conv.weight)
            model.convs[name].bias.copy_(conv.bias)
        for name, add in source.adds.items():
            model.affines[name].weight.copy_(add.weight)
            model.affines[name].bias.copy_(add.bias)
    model.enforce_dpu_limits()
    return model
