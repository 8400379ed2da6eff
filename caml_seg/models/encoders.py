"""Per-agent, per-modality encoders: a ResNet-18 trunk to stride 32 (7×7×512 at 224²).

Depth enters as one channel. The model receives metres with 0 = invalid (the dataset's
convention) and normalises inside, so every caller feeds the same thing:

    x = log(1 + clamp(d, 0, depth_max)) / log(1 + depth_max)    for valid pixels (d > 0, finite)
    x = 0                                                        for invalid pixels

The log scale keeps indoor (0.3–8 m) and outdoor (up to tens of metres) depth in one range
[0, 1]; valid depths start at the sensor's minimum range (≥ 0.1 m → x ≥ 0.03). Invalid pixels
map to exactly 0, which the bias-free first convolution turns into no evidence at all, rather
than into "very near" or "very far".
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torchvision
from torch import nn

from caml_seg.errors import DataError

#: Output channels of each stage the encoder returns: stride 4, 8, 16, 32.
STAGE_CHANNELS = {"c2": 64, "c3": 128, "c4": 256, "c5": 512}
FEATURE_CHANNELS = STAGE_CHANNELS["c5"]


def normalize_depth(depth_m: torch.Tensor, depth_max: float) -> torch.Tensor:
    """Metres (0 = invalid) → the one-channel encoder input described in the module docstring."""
    valid = torch.isfinite(depth_m) & (depth_m > 0)
    d = torch.where(valid, depth_m, torch.zeros_like(depth_m)).clamp(0.0, depth_max)
    return torch.where(valid, torch.log1p(d) / math.log1p(depth_max), torch.zeros_like(d))


class ResNet18Encoder(nn.Module):
    """torchvision ResNet-18 without its pooling and fc layers; returns stride 4, 8, 16, 32 maps.

    Parameter names equal torchvision's (``conv1.weight``, ``layer4.1.bn2.bias``...), so a
    torchvision state dict loads directly (see :func:`load_pretrained`).
    """

    def __init__(self, in_channels: int = 3):
        super().__init__()
        net = torchvision.models.resnet18(weights=None)
        if in_channels != 3:
            net.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
            nn.init.kaiming_normal_(net.conv1.weight, mode="fan_out", nonlinearity="relu")
        self.in_channels = in_channels
        self.conv1, self.bn1, self.relu, self.maxpool = net.conv1, net.bn1, net.relu, net.maxpool
        self.layer1, self.layer2, self.layer3, self.layer4 = net.layer1, net.layer2, net.layer3, net.layer4

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        c2 = self.layer1(self.maxpool(self.relu(self.bn1(self.conv1(x)))))
        c3 = self.layer2(c2)
        c4 = self.layer3(c3)
        c5 = self.layer4(c4)
        return {"c2": c2, "c3": c3, "c4": c4, "c5": c5}


def read_torchvision_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A torchvision ResNet-18 state dict from a local file (never downloads)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "pretrained weights file not found")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a data error for the user
        raise DataError(path, f"cannot be read as a torch state dict ({exc})") from None
    if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or "conv1.weight" not in obj or "layer4.1.bn2.weight" not in obj:
        raise DataError(path, "is not a torchvision ResNet-18 state dict (no conv1.weight / layer4.1.bn2.weight)")
    return obj


def load_pretrained(encoder: ResNet18Encoder, state: dict[str, torch.Tensor], path: str | Path = "<state>") -> None:
    """Load torchvision ResNet-18 weights into ``encoder``; a 1-channel conv1 gets the RGB mean."""
    own = encoder.state_dict()
    picked = {}
    for key, value in own.items():
        if key not in state:
            raise DataError(path, f"pretrained weights lack {key!r}")
        w = state[key]
        if key == "conv1.weight" and encoder.in_channels != w.shape[1]:
            if encoder.in_channels != 1:
                raise DataError(path, f"cannot adapt conv1 with {w.shape[1]} channels to {encoder.in_channels}")
            w = w.mean(dim=1, keepdim=True)
        if w.shape != value.shape:
            raise DataError(path, f"{key} has shape {tuple(w.shape)}, expected {tuple(value.shape)}")
        picked[key] = w
    encoder.load_state_dict(picked)
