"""The deployable form: SuperPoint rewritten into an exactly equivalent, DPU-friendly graph.

Every quantisation path (amd-quark on the PC, vai_q_pytorch in the Vitis AI docker, Brevitas
for QAT) starts from this one network, so a fix point means the same tensor everywhere.

The form is a chain of ``conv -> ReLU [-> per-channel affine]`` units with max-pools, and two
heads ending in plain convs (raw ``semi`` and ``desc``). It is reached by exact rewrites only:

* a BatchNorm right after a conv (the heads' last 1x1 convs of the open layout) folds into it;
* a BatchNorm after a ReLU, y = a * relu(z) + b, cannot fold into its conv; it stays as a
  per-channel affine, a depthwise 1x1 conv (weight a, bias b), which the DPU runs;
* equalisation rescales per channel with positive factors, exact because ReLU and max-pool
  commute with them and zero padding stays zero: the conv's output channel k by s1_k, the
  affine (a, b) by (s2_k / s1_k, s2_k) and the consumers' input channel k by 1 / s2_k. s1, s2
  make the three per-channel ranges (conv weights, affine weight, consumer weights) equal to
  their geometric mean, so none of the three tensors has a few channels that set its
  per-tensor int8 range for all the others. Without an affine (MagicLeap layout) it is the
  two-way cross-layer equalisation of Nagel et al. (2019).

Runs on Python 3.7 / PyTorch 1.10 (the Vitis AI 2.5 docker quantises this module).
"""

from collections import OrderedDict
from typing import Dict, List, Optional, Tuple

import torch
from torch import nn

from ..core.errors import ModelError
from .superpoint import MagicLeapSuperPoint, OpenSuperPoint

BACKBONE = ("conv1a", "conv1b", "conv2a", "conv2b", "conv3a", "conv3b", "conv4a", "conv4b")
POOL_AFTER = ("conv1b", "conv2b", "conv3b")
HEADS = (("convPa", "convPb"), ("convDa", "convDb"))


def channel_affine(scale: torch.Tensor, shift: torch.Tensor) -> nn.Conv2d:
    """a * x + b per channel, as a plain depthwise 1x1 ``nn.Conv2d`` (a DPU op; vai_q_pytorch's QatProcessor
    refuses subclasses of torch's modules)."""
    channels = scale.numel()
    conv = nn.Conv2d(channels, channels, 1, groups=channels, bias=True)
    with torch.no_grad():
        conv.weight.copy_(scale.reshape(-1, 1, 1, 1))
        conv.bias.copy_(shift.reshape(-1))
    return conv


class DeployableSuperPoint(nn.Module):
    """conv -> ReLU [-> affine] units, max-pools after conv1b/2b/3b, heads Pa->Pb and Da->Db.

    Every op is its own module, used once (a ReLU per unit, a max-pool per pool), as vai_q_pytorch's
    QatProcessor requires; none holds parameters, so the state-dict keys are those of the convs and affines.

    Output: (semi [B, 65, H/8, W/8], desc [B, 256, H/8, W/8]), like the source network.
    ``affines`` holds the per-channel (scale, shift) after the ReLU of each unit that has one.
    """

    layout = "deployable"

    def __init__(self, convs: Dict[str, nn.Conv2d], affines: Dict[str, Tuple[torch.Tensor, torch.Tensor]]):
        super().__init__()
        self.convs = nn.ModuleDict(OrderedDict((k, convs[k]) for k in BACKBONE + HEADS[0] + HEADS[1]))
        self.adds = nn.ModuleDict(OrderedDict((k, channel_affine(*v)) for k, v in affines.items()))
        units = BACKBONE + (HEADS[0][0], HEADS[1][0])
        self.relus = nn.ModuleDict(OrderedDict((k, nn.ReLU(inplace=False)) for k in units))
        self.pools = nn.ModuleDict(OrderedDict((k, nn.MaxPool2d(kernel_size=2, stride=2)) for k in POOL_AFTER))

    def unit(self, name: str, x: torch.Tensor) -> torch.Tensor:
        """conv -> ReLU, then the unit's affine if it has one."""
        x = self.relus[name](self.convs[name](x))
        if name in self.adds:
            x = self.adds[name](x)
        return x

    def forward(self, image: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        x = image
        for name in BACKBONE:
            x = self.unit(name, x)
            if name in self.pools:
                x = self.pools[name](x)
        semi = self.convs["convPb"](self.unit("convPa", x))
        desc = self.convs["convDb"](self.unit("convDa", x))
        return semi, desc


def _copy_conv(conv: nn.Conv2d) -> nn.Conv2d:
    new = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, padding=conv.padding, bias=True)
    with torch.no_grad():
        new.weight.copy_(conv.weight.detach().double())
        new.bias.copy_(conv.bias.detach() if conv.bias is not None else torch.zeros(conv.out_channels))
    return new.double()


def _bn_affine(bn: nn.BatchNorm2d) -> Tuple[torch.Tensor, torch.Tensor]:
    """(a, b) with bn(x) = a * x + b per channel, in float64."""
    a = bn.weight.detach().double() / torch.sqrt(bn.running_var.detach().double() + bn.eps)
    return a, bn.bias.detach().double() - a * bn.running_mean.detach().double()


def consumers(name: str) -> List[str]:
    """The convs that read the output of unit ``name``."""
    if name == BACKBONE[-1]:
        return [HEADS[0][0], HEADS[1][0]]
    if name in BACKBONE:
        return [BACKBONE[BACKBONE.index(name) + 1]]
    return [head for first, head in HEADS if first == name]


def _from_magicleap(net: MagicLeapSuperPoint):
    return {k: _copy_conv(getattr(net, k)) for k in BACKBONE + HEADS[0] + HEADS[1]}, {}


def _from_open(net: OpenSuperPoint):
    """Convs and adds of the open layout after the exact BatchNorm rewrites."""
    blocks = [b for stage in net.backbone for b in stage if not isinstance(b, nn.MaxPool2d)]
    blocks += [net.detector[0], net.descriptor[0], net.detector[1], net.descriptor[1]]
    names = list(BACKBONE) + ["convPa", "convDa", "convPb", "convDb"]
    convs, affines = {}, {}
    for name, block in zip(names, blocks):
        conv = _copy_conv(block.conv)
        a, b = _bn_affine(block.bn)
        if isinstance(block.activation, nn.Identity):  # conv -> BN: fold
            with torch.no_grad():
                conv.weight.mul_(a.view(-1, 1, 1, 1))
                conv.bias.copy_(a * conv.bias + b)
        else:  # conv -> ReLU -> BN: a per-channel affine after the ReLU
            if not bool((a > 0).all()):
                bad = [int(i) for i in torch.nonzero(a <= 0).flatten()[:5]]
                raise ModelError(
                    "{}: BatchNorm after ReLU has non-positive scale in channels {}; equalisation needs "
                    "a > 0 (positive factors commute with ReLU and max-pool)".format(name, bad)
                )
            affines[name] = (a, b)
        convs[name] = conv
    return convs, affines


def equalize(
    convs: Dict[str, nn.Conv2d], affines: Dict[str, Tuple[torch.Tensor, torch.Tensor]], iterations: int = 8
) -> None:
    """Equalisation in place (see the module docstring): per unit and channel, the ranges of the
    conv's output channel, the affine weight and the consumers' input channel become equal."""
    for _ in range(iterations):
        for name in BACKBONE + (HEADS[0][0], HEADS[1][0]):
            producer = convs[name]
            users = [convs[c] for c in consumers(name)]
            r1 = producer.weight.detach().abs().amax(dim=(1, 2, 3))
            r3 = torch.stack([u.weight.detach().abs().amax(dim=(0, 2, 3)) for u in users]).amax(dim=0)
            live = (r1 > 1e-12) & (r3 > 1e-12)
            if name in affines:
                a, b = affines[name]
                target = torch.pow(r1 * a * r3, 1.0 / 3.0)
            else:
                a = b = None
                target = torch.sqrt(r1 * r3)
            s1 = torch.where(live, target / r1.clamp_min(1e-30), torch.ones_like(r1))
            s2 = torch.where(live, r3 / target.clamp_min(1e-30), torch.ones_like(r1)) if a is not None else s1
            with torch.no_grad():
                producer.weight.mul_(s1.view(-1, 1, 1, 1))
                producer.bias.mul_(s1)
                if a is not None:
                    affines[name] = (a * s2 / s1, b * s2)
                for u in users:
                    u.weight.div_(s2.view(1, -1, 1, 1))


def deployable(net: nn.Module, equalization: bool = True, iterations: int = 8) -> DeployableSuperPoint:
    """The deployable form of a loaded SuperPoint (either layout), in float32 eval mode."""
    if isinstance(net, DeployableSuperPoint):
        return net
    if isinstance(net, OpenSuperPoint):
        convs, affines = _from_open(net)
    elif isinstance(net, MagicLeapSuperPoint):
        convs, affines = _from_magicleap(net)
    else:
        raise ModelError("deployable() takes a SuperPoint network from models/, got {}".format(type(net).__name__))
    if equalization:
        equalize(convs, affines, iterations)
    model = DeployableSuperPoint(convs, affines)
    return model.float().eval()


def max_relative_difference(a: nn.Module, b: nn.Module, image: torch.Tensor) -> Dict[str, float]:
    """max |a - b| / max |a| per head on ``image`` [B, 1, H, W]."""
    with torch.no_grad():
        out_a, out_b = a(image), b(image)
    return {
        name: float((x - y).abs().max() / x.abs().max().clamp_min(1e-12))
        for name, x, y in zip(("semi", "desc"), out_a, out_b)
    }


def describe(model: DeployableSuperPoint) -> List[Dict[str, object]]:
    """Per unit: weight range, and whether an add follows (for reports)."""
    rows = []
    for name, conv in model.convs.items():
        w = conv.weight.detach()
        row = {
            "conv": name,
            "shape": list(w.shape),
            "weight_absmax": float(w.abs().max()),
            "affine": name in model.adds,
        }
        if name in model.adds:
            row["affine_scale_absmax"] = float(model.adds[name].weight.detach().abs().max())
            row["affine_shift_absmax"] = float(model.adds[name].bias.detach().abs().max())
        rows.append(row)
    return rows


def unit_order() -> List[str]:
    """Conv names in execution order (backbone, then detector head, then descriptor head)."""
    return list(BACKBONE) + [HEADS[0][0], HEADS[0][1], HEADS[1][0], HEADS[1][1]]


def channel_ranges(model: DeployableSuperPoint) -> Dict[str, Optional[float]]:
    """Ratio of the largest to the smallest output-channel weight range of each conv."""
    out = {}
    for name, conv in model.convs.items():
        r = conv.weight.detach().abs().amax(dim=(1, 2, 3))
        out[name] = float(r.max() / r[r > 0].min()) if bool((r > 0).any()) else None
    return out
