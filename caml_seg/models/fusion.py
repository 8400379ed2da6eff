"""Fusion of feature maps across agents (concat + 1×1 conv) and across modalities (cross-attention).

Absent inputs are described by boolean masks of shape (B,): an absent map is all zeros and
its contribution is masked out, so no module ever needs a special "missing" class.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def _mask(present: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return present.to(dtype=like.dtype).view(-1, *([1] * (like.dim() - 1)))


class AgentFusion(nn.Module):
    """The paper's agent fusion: concatenate the agents' maps channel-wise, 1×1 conv back to C.

    An absent agent's map is zeroed before the concatenation, so the output is exactly what
    the convolution makes of the agents that are there (the weights of the missing one see
    zeros). Training with ``agent_dropout`` teaches the model to expect that case.
    """

    def __init__(self, agents: list[str], channels: int):
        super().__init__()
        self.agents = list(agents)
        self.proj = nn.Conv2d(len(self.agents) * channels, channels, kernel_size=1)

    def forward(self, maps: dict[str, torch.Tensor], present: dict[str, torch.Tensor]) -> torch.Tensor:
        x = torch.cat([maps[a] * _mask(present[a], maps[a]) for a in self.agents], dim=1)
        return self.proj(x)


def sincos_position(h: int, w: int, channels: int, device, dtype) -> torch.Tensor:
    """Fixed 2D sine-cosine position code, (h·w, channels); any map size, no parameters."""
    quarter = channels // 4
    freq = torch.exp(-math.log(10000.0) * torch.arange(quarter, device=device, dtype=torch.float32) / quarter)
    ys = torch.arange(h, device=device, dtype=torch.float32)[:, None] * freq  # (h, q)
    xs = torch.arange(w, device=device, dtype=torch.float32)[:, None] * freq  # (w, q)
    ys = torch.cat([ys.sin(), ys.cos()], dim=1)[:, None, :].expand(h, w, 2 * quarter)
    xs = torch.cat([xs.sin(), xs.cos()], dim=1)[None, :, :].expand(h, w, 2 * quarter)
    pos = torch.cat([ys, xs], dim=2).reshape(h * w, 4 * quarter)
    if pos.shape[1] < channels:
        pos = torch.cat([pos, pos.new_zeros(h * w, channels - pos.shape[1])], dim=1)
    return pos.to(dtype)


class CrossModalAttention(nn.Module):
    """Multi-head cross-attention from the query modality's map (RGB) to a context map (depth).

    Every RGB location attends to all depth locations (with a shared position code, since the
    two maps are registered); the result is added to the RGB map (pre-norm residual). Where
    the context modality is absent the residual is masked and the RGB map passes unchanged.
    """

    def __init__(self, channels: int, heads: int = 8, dropout: float = 0.0):
        super().__init__()
        self.norm_q = nn.LayerNorm(channels)
        self.norm_kv = nn.LayerNorm(channels)
        self.attn = nn.MultiheadAttention(channels, heads, dropout=dropout, batch_first=True)

    def forward(self, query: torch.Tensor, context: torch.Tensor, context_present: torch.Tensor) -> torch.Tensor:
        b, c, h, w = query.shape
        q = query.flatten(2).transpose(1, 2)  # (B, hw, C)
        kv = context.flatten(2).transpose(1, 2)
        pos = sincos_position(h, w, c, query.device, q.dtype)
        qn, kvn = self.norm_q(q), self.norm_kv(kv)
        out, _ = self.attn(qn + pos, kvn + pos, kvn, need_weights=False)
        out = q + out * _mask(context_present, out)
        return out.transpose(1, 2).reshape(b, c, h, w)
