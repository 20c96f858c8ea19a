"""The Brevitas SuperPoint (``build_qat_model``) and the DPU compiler's shift limits on its fix points."""

from typing import Dict, List, Sequence, Tuple

from ...core.fixed_point import SHIFT_CUT_RANGE, shift_bias_range, unclipped_fix_point
from .bits import BitSpec
from .model_layout import ALL_CONVS, BACKBONE, HEAD_OUTPUT, HEADS, POOL_AFTER
from .quantizers import _brevitas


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


def build_qat_model(shapes: Dict[str, List[int]], affines: Sequence[str], spec: BitSpec, fix_points: Dict[str, int]):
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
                convs[name] = q["QuantConv2d"](
                    in_c,
                    out_c,
                    k,
                    padding=k // 2,
                    bias=True,
                    weight_quant=q["weight"](bits, fix_points[f"{name}.weight"]),
                    bias_quant=q["bias"](8, fix_points[f"{name}.bias"]),
                )
                if name in HEAD_OUTPUT:
                    outputs[HEAD_OUTPUT[name]] = q["QuantIdentity"](
                        act_quant=q["act"](bits, fix_points[HEAD_OUTPUT[name]])
                    )
                    continue
                acts[name] = q["QuantReLU"](act_quant=q["act"](bits, fix_points[f"{name}.act"], spec.dpu))
                if name in affines:
                    adds[name] = q["QuantConv2d"](
                        out_c,
                        out_c,
                        1,
                        groups=out_c,
                        bias=True,
                        weight_quant=q["weight"](bits, fix_points[f"{name}.affine.weight"]),
                        bias_quant=q["bias"](8, fix_points[f"{name}.affine.bias"]),
                    )
                    add_acts[name] = q["QuantIdentity"](act_quant=q["act"](bits, fix_points[f"{name}.affine.act"]))
            self.convs, self.acts = nn.ModuleDict(convs), nn.ModuleDict(acts)
            self.affines, self.affine_acts = nn.ModuleDict(adds), nn.ModuleDict(add_acts)
            self.outputs = nn.ModuleDict(outputs)
            self.pool = nn.MaxPool2d(kernel_size=2, stride=2)  # on-grid in, on-grid out: no requantisation

        def unit(self, name, x):
            """conv, its quantiser (ReLU), and the affine and its quantiser where the layer has one. Each quantiser
            gets its input in float32: under autocast (``QatConfig.amp``) only the convs run in bf16/fp16."""
            x = self.acts[name](self.convs[name](x).float())
            if name in self.affines:
                x = self.affine_acts[name](self.affines[name](x).float())
            return x

        def forward(self, image):
            x = self.input_quant(image)
            for name in BACKBONE:
                x = self.unit(name, x)
                if name in POOL_AFTER:
                    x = self.pool(x)
            semi = self.outputs["semi"](self.convs["convPb"](self.unit("convPa", x)).float())
            desc = self.outputs["desc"](self.convs["convDb"](self.unit("convDa", x)).float())
            return semi, desc

        def fix_points(self) -> Dict[str, int]:
            """The fix point every quantised tensor has now (what the forward pass uses)."""
            return {
                t: int(torch.round(_module_of(self, t).fix_point.detach()).item())
                for t in tensor_names(self.affine_names)
            }

        def set_fix_point(self, tensor: str, value: int) -> None:
            with torch.no_grad():
                _module_of(self, tensor).fix_point.fill_(float(value))

        def fix_point_parameters(self):
            return [_module_of(self, t).fix_point for t in tensor_names(self.affine_names)]

        def bias_values(self, tensor: str):
            """The float values of the bias ``tensor`` ("conv1a.bias", "conv1a.affine.bias")."""
            conv, rest = tensor.split(".", 1)
            return (self.affines if rest.startswith("affine.") else self.convs)[conv].bias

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


def unclip_biases(model) -> List[str]:
    """Hold every bias's fix point at or below the finest one that clips none of its current values
    (``QatConfig.bias_fix_points="unclipped"``), in place; return what moved. Run before ``enforce_dpu_limits``:
    the DPU's shift limits win where the two disagree."""
    fps = model.fix_points()
    moved = []
    for _, bias, _, _ in conv_links(model.affine_names):
        bound = unclipped_fix_point(model.bias_values(bias).detach().double().cpu().numpy(), 8, True, "STD_ROUND")
        if fps[bias] > bound:
            moved.append(f"{bias}: fix point {fps[bias]} -> {bound} (unclipped)")
            model.set_fix_point(bias, bound)
    return moved


def shift_report(model) -> List[Dict[str, int]]:
    """shift_cut and shift_bias of every conv (for the export report and the tests)."""
    fps = model.fix_points()
    rows = []
    for weight, bias, act_in, act_out in conv_links(model.affine_names):
        rows.append(
            {
                "conv": weight[: -len(".weight")],
                "shift_cut": fps[weight] + fps[act_in] - fps[act_out],
                "shift_bias": fps[weight] + fps[act_in] - fps[bias],
            }
        )
    return rows
