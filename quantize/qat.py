"""Quantisation-aware training (QAT) of the deployable form with Brevitas, in the DPU's scheme.

Every weight, bias and activation is fake-quantised exactly as the DPUCZDX8G computes it:
per tensor, symmetric (zero point 0), power-of-two scale 2**-fix_point, int8 [-128, 127];
weights and bias round half away from zero (std::round), activations and the input half up
(floor(x + 0.5)); bias is int8 with its own fix point. The fix point of each tensor is a
Brevitas parameter (rounded with a straight-through estimator), initialised by an MSE search
on real images and trained with the weights; after every step the DPU compiler's shift limits
(shift_cut = fp_w + fp_in - fp_out in [0, 16], shift_bias = fp_w + fp_in - fp_b in
[min(0, shift_cut - 16), 15], as amd-quark's AdjustShiftCut/AdjustShiftBias) are enforced, so
what trains is what the DPU runs and what quantize/qat_export.py writes.

Bit widths are set per layer group (``parse_bits``): "8" is the DPU model; "4", "3" and "4-2-4"
(4 bits in conv1a and in the last convs of both heads, 2 elsewhere) are the paper's low-bit
variants, for FINN-style targets (after a ReLU they use unsigned codes, as a low-bit target
would; bias and input stay 8-bit). Progressive quantisation: start INT3 and 4-2-4 from the
trained INT4 checkpoint (``init``).

Training (``train``): the SuperPoint losses against Homographic Adaptation labels
(quantize/labels.py) — 65-way cell cross-entropy on an image and its random warp, and the
descriptor hinge loss over the warped pair — plus optional distillation to the float model
(65-way KL on the cells and 1 - cosine on the normalised coarse descriptors), which keeps the
INT8 model close to the FP32 reference where the few training images say little.
"""
import io
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..models.deployable import BACKBONE, HEADS, POOL_AFTER
from ..runtime.errors import ConfigError, WeightsError
from ..runtime.fixed_point import SHIFT_CUT_RANGE, shift_bias_range
from ..runtime.io import write_bytes_atomic

CHECKPOINT_KIND = "superpoint-dpu-qat"
LAST_CONVS = (HEADS[0][1], HEADS[1][1])  # convPb (semi), convDb (desc)
UNITS = BACKBONE + (HEADS[0][0], HEADS[1][0])  # conv -> ReLU [-> affine]
ALL_CONVS = UNITS + LAST_CONVS
HEAD_OUTPUT = {"convPb": "semi", "convDb": "desc"}
VARIANTS = ("8", "4", "3", "4-2-4")
MIN_BITS, MAX_BITS = 2, 8


@dataclass(frozen=True)
class BitSpec:
    """Bits per conv (its weights, its affine and its output activations); bias and input are 8-bit."""

    text: str
    bits: Dict[str, int]

    @property
    def dpu(self) -> bool:
        """All 8-bit: the DPU scheme (signed codes everywhere)."""
        return all(b == 8 for b in self.bits.values())


def parse_bits(text: str) -> BitSpec:
    """"B" (every layer B bits) or "F-M-L" (conv1a F, the heads' last convs L, the rest M); B in 2..8."""
    parts = str(text).strip().split("-")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        values = []
    if len(values) not in (1, 3) or any(not MIN_BITS <= v <= MAX_BITS for v in values):
        raise ConfigError(f"bit-width spec {text!r} does not parse: use one number of bits ({MIN_BITS}..{MAX_BITS}, "
                          f"e.g. 8 or 4) or first-middle-last such as 4-2-4; the paper's variants are "
                          f"{', '.join(VARIANTS)}")
    if len(values) == 1:
        return BitSpec(str(text), {name: values[0] for name in ALL_CONVS})
    first, middle, last = values
    bits = {name: middle for name in ALL_CONVS}
    bits[BACKBONE[0]] = first
    for name in LAST_CONVS:
        bits[name] = last
    return BitSpec(str(text), bits)


def _brevitas():
    """The Brevitas pieces, imported on first use (heavy), with the DPU quantisers built once."""
    global _Q
    if _Q is None:
        _Q = _build_quantizers()
    return _Q


_Q = None


def _build_quantizers():
    import torch
    from torch import nn

    from ..runtime.errors import require

    require("brevitas", "host")
    from brevitas.nn import QuantConv2d, QuantIdentity, QuantReLU
    from brevitas.quant.fixed_point import (Int8ActPerTensorFixedPoint, Int8BiasPerTensorFixedPointInternalScaling,
                                            Int8WeightPerTensorFixedPoint)

    class HalfUpSte(nn.Module):
        """floor(x + 0.5) forward, identity gradient: the DPU's activation rounding."""

        def __init__(self):
            super().__init__()

        def forward(self, x):
            return x + (torch.floor(x + 0.5) - x).detach()

    class HalfAwaySte(nn.Module):
        """sign(x) floor(|x| + 0.5) forward, identity gradient: std::round, for weights and bias."""

        def __init__(self):
            super().__init__()

        def forward(self, x):
            return x + (torch.sign(x) * torch.floor(torch.abs(x) + 0.5) - x).detach()

    class FixPointScaling(nn.Module):
        """Scale 2**-round(fix_point), the fix point a trained parameter (straight-through rounding)."""

        def __init__(self, fix_point_init: float):
            super().__init__()
            self.fix_point = nn.Parameter(torch.tensor(float(fix_point_init)))

        def forward(self, x, threshold=None):
            fp = self.fix_point + (torch.round(self.fix_point) - self.fix_point).detach()
            return torch.pow(2.0, -fp)

    class DpuWeight(Int8WeightPerTensorFixedPoint):
        scaling_impl = FixPointScaling
        narrow_range = False
        float_to_int_impl = HalfAwaySte

    class DpuBias(Int8BiasPerTensorFixedPointInternalScaling):
        scaling_impl = FixPointScaling
        narrow_range = False
        float_to_int_impl = HalfAwaySte

    class DpuAct(Int8ActPerTensorFixedPoint):
        scaling_impl = FixPointScaling
        narrow_range = False
        float_to_int_impl = HalfUpSte

    def quantizer(base, bits: int, fix_point: int, signed: bool = True):
        return type(f"{base.__name__}{bits}", (base,), {"bit_width": bits, "fix_point_init": fix_point,
                                                         "signed": signed})

    return {"QuantConv2d": QuantConv2d, "QuantIdentity": QuantIdentity, "QuantReLU": QuantReLU,
            "weight": lambda b, fp: quantizer(DpuWeight, b, fp), "bias": lambda b, fp: quantizer(DpuBias, b, fp),
            "act": lambda b, fp, signed=True: quantizer(DpuAct, b, fp, signed)}


def tensor_names(affines: Sequence[str]) -> List[str]:
    """Names of every quantised tensor, in execution order (the keys of ``QatSuperPoint.fix_points``)."""
    names = ["input"]
    for conv in ALL_CONVS:
        names += [f"{conv}.weight", f"{conv}.bias", HEAD_OUTPUT.get(conv, f"{conv}.act")]
        if conv in affines:
            names += [f"{conv}.affine.weight", f"{conv}.affine.bias", f"{conv}.affine.act"]
    return names


def conv_links(affines: Sequence[str]) -> List[Tuple[str, str, str, str]]:
    """(weight, bias, input activation, output activation) tensor names of every conv, for the shift limits."""
    links, output_of = [], {}
    first_of = {HEADS[0][1]: HEADS[0][0], HEADS[1][1]: HEADS[1][0]}  # convPb reads convPa, convDb reads convDa
    for k, conv in enumerate(ALL_CONVS):
        if conv in first_of:
            current = output_of[first_of[conv]]
        elif conv in (HEADS[0][0], HEADS[1][0]):
            current = output_of[BACKBONE[-1]]
        else:
            current = output_of[BACKBONE[k - 1]] if k else "input"
        out = HEAD_OUTPUT.get(conv, f"{conv}.act")
        links.append((f"{conv}.weight", f"{conv}.bias", current, out))
        if conv in affines:
            links.append((f"{conv}.affine.weight", f"{conv}.affine.bias", out, f"{conv}.affine.act"))
            out = f"{conv}.affine.act"
        output_of[conv] = out
    return links


def _module_of(model, tensor: str):
    """The Brevitas FixPointScaling module holding the fix point of ``tensor``."""
    if tensor == "input":
        quant = model.input_quant.act_quant
    elif tensor in ("semi", "desc"):
        quant = model.outputs[tensor].act_quant
    else:
        conv, rest = tensor.split(".", 1)
        affine = rest.startswith("affine.")
        kind = rest.split(".")[-1]
        if kind == "act":
            quant = (model.affine_acts if affine else model.acts)[conv].act_quant
        else:
            layer = (model.affines if affine else model.convs)[conv]
            quant = layer.weight_quant if kind == "weight" else layer.bias_quant
    if hasattr(quant, "fused_activation_quant_proxy"):
        quant = quant.fused_activation_quant_proxy
    return quant.tensor_quant.scaling_impl


def build_qat_model(shapes: Dict[str, List[int]], affines: Sequence[str], spec: BitSpec,
                    fix_points: Dict[str, int]):
    """The Brevitas network (see ``QatSuperPoint``) for conv ``shapes`` {name: [out, in, k]}."""
    import torch
    from torch import nn

    q = _brevitas()

    class QatSuperPoint(nn.Module):
        """The deployable form with every tensor fake-quantised as on the DPU; (semi, desc) like it."""

        layout = "qat"

        def __init__(self):
            super().__init__()
            self.spec, self.affine_names, self.shapes = spec, list(affines), dict(shapes)
            self.input_quant = q["QuantIdentity"](act_quant=q["act"](8, fix_points["input"]))
            convs, acts, adds, add_acts, outputs = {}, {}, {}, {}, {}
            for name in ALL_CONVS:
                out_c, in_c, k = shapes[name]
                bits = spec.bits[name]
                convs[name] = q["QuantConv2d"](in_c, out_c, k, padding=k // 2, bias=True,
                                               weight_quant=q["weight"](bits, fix_points[f"{name}.weight"]),
                                               bias_quant=q["bias"](8, fix_points[f"{name}.bias"]))
                if name in HEAD_OUTPUT:
                    outputs[HEAD_OUTPUT[name]] = q["QuantIdentity"](
                        act_quant=q["act"](bits, fix_points[HEAD_OUTPUT[name]]))
                    continue
                acts[name] = q["QuantReLU"](act_quant=q["act"](bits, fix_points[f"{name}.act"], spec.dpu))
                if name in affines:
                    adds[name] = q["QuantConv2d"](
                        out_c, out_c, 1, groups=out_c, bias=True,
                        weight_quant=q["weight"](bits, fix_points[f"{name}.affine.weight"]),
                        bias_quant=q["bias"](8, fix_points[f"{name}.affine.bias"]))
                    add_acts[name] = q["QuantIdentity"](act_quant=q["act"](bits, fix_points[f"{name}.affine.act"]))
            self.convs, self.acts = nn.ModuleDict(convs), nn.ModuleDict(acts)
            self.affines, self.affine_acts = nn.ModuleDict(adds), nn.ModuleDict(add_acts)
            self.outputs = nn.ModuleDict(outputs)
            self.pool = nn.MaxPool2d(kernel_size=2, stride=2)  # on-grid in, on-grid out: no requantisation

        def unit(self, name, x):
            x = self.acts[name](self.convs[name](x))
            if name in self.affines:
                x = self.affine_acts[name](self.affines[name](x))
            return x

        def forward(self, image):
            x = self.input_quant(image)
            for name in BACKBONE:
                x = self.unit(name, x)
                if name in POOL_AFTER:
                    x = self.pool(x)
            semi = self.outputs["semi"](self.convs["convPb"](self.unit("convPa", x)))
            desc = self.outputs["desc"](self.convs["convDb"](self.unit("convDa", x)))
            return semi, desc

        def fix_points(self) -> Dict[str, int]:
            """The fix point every quantised tensor has now (what the forward pass uses)."""
            return {t: int(torch.round(_module_of(self, t).fix_point.detach()).item())
                    for t in tensor_names(self.affine_names)}

        def set_fix_point(self, tensor: str, value: int) -> None:
            with torch.no_grad():
                _module_of(self, tensor).fix_point.fill_(float(value))

        def fix_point_parameters(self):
            return [_module_of(self, t).fix_point for t in tensor_names(self.affine_names)]

        def enforce_dpu_limits(self) -> List[str]:
            """Move weight/bias fix points into the DPU's shift limits (INT8 only); return what moved."""
            if not self.spec.dpu:
                return []
            return enforce_shift_limits(self)

    return QatSuperPoint()


def enforce_shift_limits(model) -> List[str]:
    """amd-quark's AdjustShiftCut then AdjustShiftBias on the model's fix points, in place."""
    fps = model.fix_points()
    moved = []
    for weight, bias, act_in, act_out in conv_links(model.affine_names):
        cut = fps[weight] + fps[act_in] - fps[act_out]
        if not SHIFT_CUT_RANGE[0] <= cut <= SHIFT_CUT_RANGE[1]:
            new = min(max(cut, SHIFT_CUT_RANGE[0]), SHIFT_CUT_RANGE[1]) + fps[act_out] - fps[act_in]
            moved.append(f"{weight}: fix point {fps[weight]} -> {new} (shift_cut {cut})")
            fps[weight] = new
            model.set_fix_point(weight, new)
            cut = fps[weight] + fps[act_in] - fps[act_out]
        shift_bias = fps[weight] + fps[act_in] - fps[bias]
        low, high = shift_bias_range(cut)
        if not low <= shift_bias <= high:
            new = fps[weight] + fps[act_in] - min(max(shift_bias, low), high)
            moved.append(f"{bias}: fix point {fps[bias]} -> {new} (shift_bias {shift_bias})")
            fps[bias] = new
            model.set_fix_point(bias, new)
    return moved


def shift_report(model) -> List[Dict[str, int]]:
    """shift_cut and shift_bias of every conv (for the export report and the tests)."""
    fps = model.fix_points()
    rows = []
    for weight, bias, act_in, act_out in conv_links(model.affine_names):
        rows.append({"conv": weight[: -len(".weight")], "shift_cut": fps[weight] + fps[act_in] - fps[act_out],
                     "shift_bias": fps[weight] + fps[act_in] - fps[bias]})
    return rows


# ---------------------------------------------------------------- initial fix points

def best_fix_point(values, bits: int, signed: bool, mode: str) -> int:
    """The power-of-two fix point with the least squared error for ``values`` (a torch tensor)."""
    import torch

    v = values.detach().double().flatten()
    top = float(v.abs().max())
    if top == 0.0:
        return 0
    lo, hi = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if signed else (0, 2 ** bits - 1)
    start = int(np.floor(np.log2(hi / top)))  # the finest fix point that does not clip the largest value
    best, best_err = start, float("inf")
    for fp in range(start - 2, start + 8):
        x = v * 2.0 ** fp
        r = torch.floor(x + 0.5) if mode == "half-up" else torch.sign(x) * torch.floor(x.abs() + 0.5)
        err = float(((torch.clamp(r, lo, hi) * 2.0 ** -fp - v) ** 2).sum())
        if err < best_err:
            best, best_err = fp, err
    return best


def _interior(t, ring: int = 1):
    """The H/8 maps without their border ring of cells (zero padding makes them outliers; quantize/outliers.py)."""
    return t[..., ring:t.shape[-2] - ring, ring:t.shape[-1] - ring] if min(t.shape[-2:]) > 2 * ring + 1 else t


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
    try:
        with torch.no_grad():
            for image in images:
                source(torch.from_numpy(np.ascontiguousarray(image, np.float32))[None, None])
    finally:
        for h in hooks:
            h.remove()
    coarse = images.shape[1] // 8
    for name in ALL_CONVS:
        bits = spec.bits[name]
        conv = source.convs[name]
        fps[f"{name}.weight"] = best_fix_point(conv.weight, bits, True, "half-away")
        fps[f"{name}.bias"] = best_fix_point(conv.bias, 8, True, "half-away")
        key = HEAD_OUTPUT.get(name, f"{name}.pre")
        acts = [torch.relu(a) if key.endswith(".pre") else a for a in captured[key]]
        acts = [_interior(a) if a.shape[-2] == coarse else a for a in acts]
        fps[HEAD_OUTPUT.get(name, f"{name}.act")] = best_fix_point(torch.cat([a.flatten() for a in acts]), bits,
                                                                   spec.dpu or key in ("semi", "desc"), "half-up")
        if name in source.adds:
            add = source.adds[name]
            fps[f"{name}.affine.weight"] = best_fix_point(add.weight, bits, True, "half-away")
            fps[f"{name}.affine.bias"] = best_fix_point(add.bias, 8, True, "half-away")
            acts = [_interior(a) if a.shape[-2] == coarse else a for a in captured[f"{name}.affine.act"]]
            fps[f"{name}.affine.act"] = best_fix_point(torch.cat([a.flatten() for a in acts]), bits, True, "half-up")
    return fps


def conv_shapes(source) -> Dict[str, List[int]]:
    return {name: [int(c.out_channels), int(c.in_channels), int(c.kernel_size[0])]
            for name, c in source.convs.items()}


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


# ---------------------------------------------------------------- checkpoints

def save_checkpoint(path, model, optimizer=None, step: int = 0, state: Optional[Dict] = None) -> Path:
    """The model (float weights and fix points), optimizer and loop state, written atomically."""
    import torch

    payload = {"kind": CHECKPOINT_KIND, "bits": model.spec.text, "shapes": model.shapes,
               "affines": model.affine_names, "fix_points": model.fix_points(),
               "model": model.state_dict(), "step": step, "state": state or {}}
    if optimizer is not None:
        payload["optimizer"] = optimizer.state_dict()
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
        raise WeightsError(f"{path} is not a superpoint-dpu QAT checkpoint (found {keys}); pass a checkpoint "
                           f"written by `superpoint-dpu qat` (OUT/checkpoint.pt)")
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


# ---------------------------------------------------------------- training

LR_SCHEDULES = ("constant", "cosine")


@dataclass
class QatConfig:
    """What and how to train. ``size`` (H, W) multiples of 8; ``device`` "cpu" or "cuda"."""

    bits: str = "8"
    steps: int = 200
    batch: int = 2
    size: Tuple[int, int] = (240, 320)
    lr: float = 1e-4
    fix_point_lr: float = 5e-3
    lr_schedule: str = "constant"
    distill: float = 1.0  # re-checked on the held-out pairs (docs/HELD_OUT.md): 1 beats 4 on prec@3
    descriptor_weight: float = 1.0
    positive_margin: float = 1.0
    negative_margin: float = 0.2
    calibration_images: int = 4
    checkpoint_every: int = 25
    seed: int = 0
    device: str = "cpu"
    warp: Dict = field(default_factory=lambda: {"scale": 0.15, "rotation_deg": 15.0, "perspective": 0.08,
                                                 "translation": 0.08})

    def __post_init__(self):
        parse_bits(self.bits)
        self.size = tuple(int(v) for v in self.size)
        if self.size[0] % 8 or self.size[1] % 8 or min(self.size) < 32:
            raise ConfigError(f"the training size must be multiples of 8 and at least 32x32, got {self.size}")
        if self.steps < 0 or self.batch < 1:
            raise ConfigError(f"steps must be >= 0 and batch >= 1, got {self.steps}, {self.batch}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        if self.device not in ("cpu", "cuda"):
            raise ConfigError(f"device must be 'cpu' or 'cuda', got {self.device!r}")


@dataclass
class QatResult:
    checkpoint: str
    steps: int
    seconds: float
    losses: List[Dict[str, float]]
    fix_points: Dict[str, int]
    shift_moves: List[str]


def cell_targets(keypoints: np.ndarray, scores: np.ndarray, height: int, width: int) -> np.ndarray:
    """65-way class per 8x8 cell [H/8, W/8]: the best label point's position i*8+j in the cell, 64 if none."""
    target = np.full((height // 8, width // 8), 64, np.int64)
    if len(keypoints):
        xy = np.rint(keypoints).astype(np.int64)
        ok = (xy[:, 0] >= 0) & (xy[:, 0] < width) & (xy[:, 1] >= 0) & (xy[:, 1] < height)
        xy, s = xy[ok], scores[ok]
        for k in np.argsort(s, kind="stable"):  # ascending: the best point of a cell is written last
            x, y = xy[k]
            target[y // 8, x // 8] = (y % 8) * 8 + x % 8
    return target


def make_batch(images: np.ndarray, labels, indices: Sequence[int], rng: np.random.Generator, warp_config):
    """Image, warp, their 65-way targets, the warp's valid cells and H for each index (numpy)."""
    import cv2

    from ..evaluation.homography import warp_points
    from .labels import random_homography

    height, width = images.shape[1:]
    ones = np.ones((height, width), np.float32)
    out = {"image": [], "warped": [], "target": [], "target_warped": [], "valid": [], "h": []}
    for i in indices:
        h = random_homography(rng, height, width, warp_config)
        label = labels[i]
        warped = cv2.warpPerspective(images[i], h, (width, height), flags=cv2.INTER_LINEAR)
        valid = cv2.erode(cv2.warpPerspective(ones, h, (width, height), flags=cv2.INTER_NEAREST),
                          np.ones((7, 7), np.uint8))
        cells = valid.reshape(height // 8, 8, width // 8, 8).mean(axis=(1, 3)) > 0.99
        moved = warp_points(label.keypoints, h) if len(label.keypoints) else np.zeros((0, 2))
        inside = np.all(np.isfinite(moved), axis=1)
        moved, scores = moved[inside], label.scores[inside]
        out["image"].append(images[i])
        out["warped"].append(warped)
        out["target"].append(cell_targets(label.keypoints, label.scores, height, width))
        out["target_warped"].append(np.where(cells, cell_targets(moved, scores, height, width), -100))
        out["valid"].append(cells)
        out["h"].append(h)
    return {k: np.stack(v) for k, v in out.items()}


def descriptor_hinge(desc, desc_warped, h, valid, positive_margin: float, negative_margin: float):
    """SuperPoint's descriptor loss over all cell pairs of an image and its warp, balanced.

    A pair is positive when the warped centre of cell (m, n) lies within 8 px of cell (m', n')'s
    centre; the mean hinge over the positives max(0, mp - d.d') and over the negatives
    max(0, d.d' - mn) are added (balanced instead of SuperPoint's fixed weight 250).
    """
    import torch
    import torch.nn.functional as F

    b, c, hc, wc = desc.shape
    ys, xs = torch.meshgrid(torch.arange(hc, dtype=torch.float64), torch.arange(wc, dtype=torch.float64),
                            indexing="ij")
    centres = torch.stack([xs.flatten() * 8 + 3.5, ys.flatten() * 8 + 3.5, torch.ones(hc * wc, dtype=torch.float64)], 1)
    d1 = F.normalize(desc.flatten(2), dim=1)
    d2 = F.normalize(desc_warped.flatten(2), dim=1)
    total = desc.new_zeros(())
    for k in range(b):
        hk = torch.as_tensor(h[k], dtype=torch.float64)
        moved = centres @ hk.T
        moved = moved[:, :2] / moved[:, 2:3]
        dist = torch.cdist(moved, centres[:, :2])
        positive = (dist <= 8.0).to(desc.device)
        mask = torch.as_tensor(valid[k].reshape(-1), device=desc.device)[None, :].expand(hc * wc, -1)
        dots = d1[k].T @ d2[k]
        pos = positive & mask
        neg = ~positive & mask
        loss_pos = torch.clamp(positive_margin - dots[pos], min=0).mean() if bool(pos.any()) else dots.new_zeros(())
        loss_neg = torch.clamp(dots[neg] - negative_margin, min=0).mean() if bool(neg.any()) else dots.new_zeros(())
        total = total + loss_pos + loss_neg
    return total / b


def distillation(semi, desc, semi_t, desc_t):
    """65-way KL(teacher || student) per cell plus 1 - cosine of the coarse descriptors, both means."""
    import torch.nn.functional as F

    kl = F.kl_div(F.log_softmax(semi, dim=1), F.log_softmax(semi_t, dim=1), log_target=True,
                  reduction="none").sum(1).mean()
    cos = 1.0 - F.cosine_similarity(desc, desc_t, dim=1).mean()
    return kl, cos


def qat_losses(model, teacher, batch, config: QatConfig, device) -> Dict[str, "object"]:
    """The loss terms of one batch (torch scalars) and their weighted sum under "total"."""
    import torch
    import torch.nn.functional as F

    x = torch.from_numpy(np.concatenate([batch["image"], batch["warped"]]).astype(np.float32))[:, None].to(device)
    semi, desc = model(x)
    b = len(batch["image"])
    target = torch.from_numpy(np.concatenate([batch["target"], batch["target_warped"]])).to(device)
    terms = {"detector": F.cross_entropy(semi, target, ignore_index=-100)}
    terms["descriptor"] = descriptor_hinge(desc[:b], desc[b:], batch["h"], batch["valid"], config.positive_margin,
                                           config.negative_margin)
    total = terms["detector"] + config.descriptor_weight * terms["descriptor"]
    if config.distill > 0:
        with torch.no_grad():
            semi_t, desc_t = teacher(x)
        terms["kl"], terms["cosine"] = distillation(semi, desc, semi_t, desc_t)
        total = total + config.distill * (terms["kl"] + terms["cosine"])
    terms["total"] = total
    return terms


def lr_factor(config: QatConfig, step: int) -> float:
    """The multiplier of both learning rates at ``step`` (0-based) of ``config.steps``.

    "cosine" anneals from 1 to 0 over the run, so the last steps barely move the weights or the fix
    points. At 200 steps it did not beat "constant" (docs/QAT.md); it is there for longer runs.
    A resumed run with a larger ``steps`` stretches the cosine, so the learning rate rises again.
    """
    if config.lr_schedule == "constant" or config.steps <= 0:
        return 1.0
    return 0.5 * (1.0 + math.cos(math.pi * min(step, config.steps) / config.steps))


def _set_lr(optimizer, config: QatConfig, step: int) -> float:
    factor = lr_factor(config, step)
    for group, base in zip(optimizer.param_groups, (config.lr, config.fix_point_lr)):
        group["lr"] = base * factor
    return factor


def _optimizer(model, config: QatConfig):
    import torch

    fix = {id(p) for p in model.fix_point_parameters()}
    weights = [p for p in model.parameters() if id(p) not in fix]
    return torch.optim.Adam([{"params": weights, "lr": config.lr},
                             {"params": model.fix_point_parameters(), "lr": config.fix_point_lr}])


def train(images: np.ndarray, labels, out_dir, config: QatConfig = QatConfig(), weights=None, init=None,
          progress: bool = True) -> QatResult:
    """QAT on preprocessed ``images`` [N, H, W] with their ``labels`` (quantize/labels.Label list).

    Starts from the float ``weights`` (default weights) or from the QAT checkpoint ``init`` (its
    float weights; fix points recalibrated for ``config.bits``); resumes from OUT/checkpoint.pt when
    it was written with the same configuration. Checkpoints every ``checkpoint_every`` steps.
    """
    import torch
    from tqdm import tqdm

    from ..models.deployable import deployable
    from ..models.weights import load_superpoint
    from .labels import AdaptationConfig

    if len(images) == 0:
        raise ConfigError("QAT needs at least one training image")
    if len(labels) != len(images):
        raise ConfigError(f"{len(images)} images but {len(labels)} labels; make the labels for these images")
    if tuple(images.shape[1:]) != tuple(config.size):
        raise ConfigError(f"the training images are {images.shape[1]}x{images.shape[2]}, the config says "
                          f"{config.size[0]}x{config.size[1]}")
    device = torch.device(config.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was asked for but PyTorch sees no CUDA GPU; use --device cpu")
    torch.manual_seed(config.seed)
    out_dir = Path(out_dir)
    checkpoint = out_dir / "checkpoint.pt"
    spec = parse_bits(config.bits)
    net, _ = load_superpoint(weights)
    teacher = deployable(net).to(device).eval()
    rng = np.random.default_rng(config.seed)
    calib = images[rng.choice(len(images), size=min(config.calibration_images, len(images)), replace=False)]
    start, history, moves = 0, [], []
    state = {"config": asdict(config)}
    resume = read_checkpoint(checkpoint) if checkpoint.is_file() else None
    if resume is not None and _same_run(resume["state"].get("config", {}), state["config"]):
        model, payload = load_qat_model(checkpoint)
        start, history = payload["step"], payload["state"].get("history", [])
        rng.bit_generator.state = payload["state"]["rng"]
    else:
        if init is not None:
            source, _ = load_qat_model(init, spec)
            float_form = _float_form(source, teacher)
        else:
            float_form = teacher
        model = qat_from_float(float_form, spec, calib)
        payload = None
    model = model.to(device).train()
    optimizer = _optimizer(model, config)
    if payload is not None and "optimizer" in payload:
        optimizer.load_state_dict(payload["optimizer"])
    warp = AdaptationConfig(**config.warp)
    t0 = time.perf_counter()
    bar = tqdm(range(start, config.steps), desc=f"QAT int{spec.text}", unit="step", disable=not progress,
               initial=start, total=config.steps)
    for step in bar:
        indices = rng.choice(len(images), size=config.batch, replace=len(images) < config.batch)
        batch = make_batch(images, labels, indices, rng, warp)
        terms = qat_losses(model, teacher, batch, config, device)
        optimizer.zero_grad()
        terms["total"].backward()
        factor = _set_lr(optimizer, config, step)
        optimizer.step()
        moves += model.enforce_dpu_limits()
        row = {k: float(v.detach()) for k, v in terms.items()}
        history.append(row)
        bar.set_postfix({**{k: f"{v:.3f}" for k, v in row.items()}, "lr": f"{config.lr * factor:.1e}"})
        done = step + 1
        if done % config.checkpoint_every == 0 or done == config.steps:
            save_checkpoint(checkpoint, model, optimizer, done,
                            {**state, "history": history, "rng": rng.bit_generator.state})
    if start >= config.steps:
        save_checkpoint(checkpoint, model, optimizer, config.steps,
                        {**state, "history": history, "rng": rng.bit_generator.state})
    return QatResult(str(checkpoint), config.steps, time.perf_counter() - t0, history, model.fix_points(), moves)


RUN_ONLY = ("steps", "checkpoint_every", "device")  # may change when a run is resumed


def _same_run(saved: Dict, current: Dict) -> bool:
    """Whether a checkpoint's config is the current run's, up to how long and where it runs.

    A setting the checkpoint lacks (it was written before the setting existed) counts as its default.
    """
    defaults = asdict(QatConfig())
    saved = {**{k: defaults[k] for k in current if k not in saved and k in defaults}, **saved}
    return {k: v for k, v in saved.items() if k not in RUN_ONLY} == \
        {k: v for k, v in current.items() if k not in RUN_ONLY}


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
    if first:
        lines.append("loss " + ", ".join(f"{k} {first[k]:.3f} -> {last[k]:.3f}" for k in first))
    lines.append(f"{len(result.fix_points)} quantised tensors; fix points of the outputs: semi "
                 f"{result.fix_points.get('semi')}, desc {result.fix_points.get('desc')}")
    lines += [f"DPU shift limit: {m}" for m in sorted(set(result.shift_moves))[:10]]
    return "\n".join(lines)
