"""The SuperPoint network (DeTone et al., 2018) in its two published layouts, raw heads only.

Both layouts map a grey image [B, 1, H, W] in [0, 1] (H, W multiples of 8) to
``semi`` logits [B, 65, H/8, W/8] (64 pixel positions of a cell + a dustbin) and coarse
descriptors ``desc`` [B, 256, H/8, W/8]. Softmax, depth-to-space and normalisation are
left to the runtime, so that the network compiles to one DPU subgraph with two outputs.

The module and attribute names are those of the published state dicts, so a checkpoint
loads with ``load_state_dict`` unchanged. Runs on Python 3.7 / PyTorch 1.10 (Vitis AI 2.5).
"""

from collections import OrderedDict
from typing import Tuple

import torch
from torch import nn

from ..core.contract import DESC_CHANNELS, SEMI_CHANNELS

LAYOUTS = ("magicleap", "open")


class MagicLeapSuperPoint(nn.Module):
    """MagicLeap's layout (``superpoint_v1.pth``): 3x3 convs with ReLU, no BatchNorm."""

    layout = "magicleap"

    def __init__(self, in_channels: int = 1):
        super().__init__()
        c1, c2, c3, c4, c5 = 64, 64, 128, 128, 256
        self.relu = nn.ReLU(inplace=True)
        self.pool = nn.MaxPool2d(kernel_size=2, stride=2)
        self.conv1a = nn.Conv2d(in_channels, c1, 3, padding=1)
        self.conv1b = nn.Conv2d(c1, c1, 3, padding=1)
        self.conv2a = nn.Conv2d(c1, c2, 3, padding=1)
        self.conv2b = nn.Conv2d(c2, c2, 3, padding=1)
        self.conv3a = nn.Conv2d(c2, c3, 3, padding=1)
        self.conv3b = nn.Conv2d(c3, c3, 3, padding=1)
        self.conv4a = nn.Conv2d(c3, c4, 3, padding=1)
        self.conv4b = nn.Conv2d(c4, c4, 3, padding=1)
        self.convPa = nn.Conv2d(c4, c5, 3, padding=1)
        self.convPb = nn.Conv2d(c5, SEMI_CHANNELS, 1)
        self.convDa = nn.Conv2d(c4, c5, 3, padding=1)
        self.convDb = nn.Conv2d(c5, DESC_CHANNELS, 1)

    def forward(self, image: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        x = self.relu(self.conv1a(image))
        x = self.pool(self.relu(self.conv1b(x)))
        x = self.relu(self.conv2a(x))
        x = self.pool(self.relu(self.conv2b(x)))
        x = self.relu(self.conv3a(x))
        x = self.pool(self.relu(self.conv3b(x)))
        x = self.relu(self.conv4a(x))
        x = self.relu(self.conv4b(x))
        semi = self.convPb(self.relu(self.convPa(x)))
        desc = self.convDb(self.relu(self.convDa(x)))
        return semi, desc


class VGGBlock(nn.Sequential):
    """conv -> ReLU (optional) -> BatchNorm(eps 1e-3), the open layout's unit."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, relu: bool = True):
        super().__init__(
            OrderedDict(
                [
                    ("conv", nn.Conv2d(c_in, c_out, kernel_size, padding=kernel_size // 2)),
                    ("activation", nn.ReLU(inplace=True) if relu else nn.Identity()),
                    ("bn", nn.BatchNorm2d(c_out, eps=1e-3)),
                ]
            )
        )


class OpenSuperPoint(nn.Module):
    """The open layout (rpautrat/SuperPoint, glue-factory "SuperPoint open")."""

    layout = "open"

    def __init__(self, in_channels: int = 1):
        super().__init__()
        widths = [in_channels, 64, 64, 128, 128]
        blocks = []
        for i in range(1, len(widths)):
            layers = [VGGBlock(widths[i - 1], widths[i], 3), VGGBlock(widths[i], widths[i], 3)]
            if i < len(widths) - 1:
                layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
            blocks.append(nn.Sequential(*layers))
        self.backbone = nn.Sequential(*blocks)
        self.detector = nn.Sequential(VGGBlock(widths[-1], 256, 3), VGGBlock(256, SEMI_CHANNELS, 1, relu=False))
        self.descriptor = nn.Sequential(VGGBlock(widths[-1], 256, 3), VGGBlock(256, DESC_CHANNELS, 1, relu=False))

    def forward(self, image: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        x = self.backbone(image)
        return self.detector(x), self.descriptor(x)


def build_network(layout: str, in_channels: int = 1) -> nn.Module:
    """An untrained network of the given layout ("magicleap" or "open")."""
    if layout == "magicleap":
        return MagicLeapSuperPoint(in_channels)
    if layout == "open":
        return OpenSuperPoint(in_channels)
    raise ValueError("unknown SuperPoint layout {!r}; expected one of {}".format(layout, LAYOUTS))
