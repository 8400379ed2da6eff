"""FCN decoder: class logits from the fused stride-32 map, upsampled to the input size.

``fcn32s`` is the paper's head (3×3 conv, BN, ReLU, dropout, 1×1 classifier on the stride-32
map, bilinear upsampling ×32). ``fcn8s`` adds the two skip connections of Long et al.'s
FCN-8s from the ego robot's own RGB encoder (stride 16 and 8, 1×1 score layers initialised to
zero, so training starts as fcn32s): at small CPU-sized inputs a stride-32 map is only 3×3
at 96², too coarse for object boundaries. The skips are local to the ego robot; nothing extra
is communicated between robots.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

DECODERS = ("fcn32s", "fcn8s")


class FCNHead(nn.Module):
    def __init__(self, in_channels: int, num_classes: int, kind: str = "fcn32s", skip_channels=(256, 128),
                 dropout: float = 0.1):
        super().__init__()
        if kind not in DECODERS:
            raise ValueError(f"unknown decoder {kind!r}; known: {', '.join(DECODERS)}")
        self.kind = kind
        self.block = nn.Sequential(
            nn.Conv2d(in_channels, in_channels, kernel_size=3, padding=1, bias=False),
            nn.BatchNorm2d(in_channels),
            nn.ReLU(inplace=True),
            nn.Dropout2d(dropout),
        )
        self.classifier = nn.Conv2d(in_channels, num_classes, kernel_size=1)
        if kind == "fcn8s":
            self.score16 = nn.Conv2d(skip_channels[0], num_classes, kernel_size=1)
            self.score8 = nn.Conv2d(skip_channels[1], num_classes, kernel_size=1)
            for conv in (self.score16, self.score8):
                nn.init.zeros_(conv.weight)
                nn.init.zeros_(conv.bias)

    def forward(self, x: torch.Tensor, out_size: tuple[int, int], skips: dict[str, torch.Tensor] | None = None):
        logits = self.classifier(self.block(x))
        if self.kind == "fcn8s":
            c4, c3 = skips["c4"], skips["c3"]
            logits = F.interpolate(logits, size=c4.shape[-2:], mode="bilinear", align_corners=False)
            logits = logits + self.score16(c4)
            logits = F.interpolate(logits, size=c3.shape[-2:], mode="bilinear", align_corners=False)
            logits = logits + self.score8(c3)
        return F.interpolate(logits, size=out_size, mode="bilinear", align_corners=False)
