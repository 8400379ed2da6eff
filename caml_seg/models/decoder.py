"""FCN decoder: class logits from the fused stride-32 map, upsampled to the input size.

``fcn32s`` is the paper's head (3×3 conv, BN, ReLU, dropout, 1×1 classifier on the stride-32
map, bilinear upsampling ×32). ``fcn16s``/``fcn8s``/``fcn4s`` add the skip connections of
Long et al.'s FCN from the ego robot's own RGB encoder (stride 16, 8 and 4; 1×1 score layers
initialised to zero, so training starts as fcn32s and the skips only refine): at CPU-sized
inputs a stride-32 map is 3×3 at 96², too coarse for object boundaries. The skips are local to
the ego robot; nothing extra is communicated between robots.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from caml_seg.models.variants import DECODERS, SKIPS


class FCNHead(nn.Module):
    def __init__(self, in_channels: int, num_classes: int, kind: str = "fcn32s", skip_channels=None,
                 dropout: float = 0.1):
        super().__init__()
        if kind not in DECODERS:
            raise ValueError(f"unknown decoder {kind!r}; known: {', '.join(DECODERS)}")
        self.kind = kind
        self.block = nn.Sequential(
            nn.Conv2d(in_channels, in_channels, kernel_size=3, padding=1, bias=False),
            nn.BatchNorm2d(in_channels),
            nn.ReLU(inplace=True),
            nn.Dropout2d(dropout) if dropout > 0 else nn.Identity(),  # Identity: draws no random numbers
        )
        self.classifier = nn.Conv2d(in_channels, num_classes, kernel_size=1)
        self.skips = SKIPS[kind]
        self.score = nn.ModuleDict({k: nn.Conv2d(skip_channels[k], num_classes, kernel_size=1) for k in self.skips})
        for conv in self.score.values():
            nn.init.zeros_(conv.weight)
            nn.init.zeros_(conv.bias)

    def forward(self, x: torch.Tensor, out_size: tuple[int, int], skips: dict[str, torch.Tensor] | None = None):
        logits = self.classifier(self.block(x))
        for k in self.skips:
            feat = skips[k]
            logits = F.interpolate(logits, size=feat.shape[-2:], mode="bilinear", align_corners=False)
            logits = logits + self.score[k](feat)
        # the logits leave the model in fp32 and NCHW, as the losses and metrics read them; under
        # autocast and channels_last, converting this coarse map costs less than converting the
        # full-resolution one (FCN's bf16 training step at 224²: -6 %, docs/benchmarks.md)
        logits = logits.float().contiguous()
        return F.interpolate(logits, size=out_size, mode="bilinear", align_corners=False)
