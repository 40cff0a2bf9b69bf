"""Temporal fusion (paper Sec. III-A, Eq. 1): MHSA over each agent's history frames, per BEV cell.

Per agent and cell the ``T_h`` history features are tokens; a timestamp embedding ``P_l`` of each
frame's age (``agent_time_offset``, s) is added and a per-token MLP gives ``F_l' = MLP(F_l +
P_l)``; multi-head attention with the latest frame's token (k = 0) as the query and all valid
frames as keys and values gives that token's output, and

    F_t = F_l[k=0] + MHSA(Q: F_l'[0], K: F_l', V: F_l')

(one attention layer whose only output used downstream is the latest frame's, so only that query
is computed; the residual keeps the current frame's own evidence). Missing frames
(``agent_hist_valid`` False) are masked out of the keys; an agent with no valid frame gets zeros.

``downsample`` d > 1 runs the attention on d×d average-pooled features and adds the bilinearly
upsampled attention output to the full-resolution latest frame, so the cost of the attention falls
by d² while F_t keeps the backbone's resolution.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def timestamp_features(age: torch.Tensor, n_freq: int = 4, period: float = 4.0) -> torch.Tensor:
    """Sinusoidal features of a time in seconds: ``[..., 2·n_freq]`` at periods ``period / 2^i``."""
    freqs = (2.0 * math.pi / period) * (2.0 ** torch.arange(n_freq, device=age.device))
    phase = age[..., None].float() * freqs
    return torch.cat([phase.sin(), phase.cos()], -1)


class TemporalFusion(nn.Module):
    """Eq. 1 per agent: ``forward(F_l [B, A, T, C, H, W], hist_valid [B, A, T] bool, time_offset
    [B, A, T] s, agent_mask [B, A] bool | None) -> F_t [B, A, C, H, W]`` (a channels_last view:
    memory is [B, A, H, W, C], as the tokens are).

    Args:
        channels: C.
        heads: attention heads (C divisible by heads).
        downsample: extra stride of the attention (module docstring); 1 = full grid.
    """

    def __init__(self, channels: int, heads: int, downsample: int = 1):
        super().__init__()
        if channels % heads:
            raise ValueError(f"heads: must divide channels ({channels}), got {heads}")
        self.heads, self.downsample = heads, downsample
        self.time_embed = nn.Sequential(
            nn.Linear(8, channels), nn.ReLU(inplace=True), nn.Linear(channels, channels)
        )
        self.token_mlp = nn.Sequential(
            nn.Linear(channels, channels), nn.ReLU(inplace=True), nn.Linear(channels, channels)
        )
        self.q = nn.Linear(channels, channels)
        self.kv = nn.Linear(channels, 2 * channels)
        self.out = nn.Linear(channels, channels)

    def forward(
        self,
        features: torch.Tensor,
        hist_valid: torch.Tensor,
        time_offset: torch.Tensor,
        agent_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        b, a, t, c, h, w = features.shape
        valid = hist_valid.bool()
        if agent_mask is not None:
            valid = valid & agent_mask.bool()[..., None]
        rows = valid.any(-1).reshape(-1).nonzero().squeeze(1)  # agents with some frame
        # Channels last throughout ([.., H, W, C] tensors; free views if F_l is stored so).
        out = features.new_zeros(b * a, h, w, c)
        if rows.numel() == 0:
            return out.view(b, a, h, w, c).permute(0, 1, 4, 2, 3)
        x = features.permute(0, 1, 2, 4, 5, 3).reshape(b * a, t, h, w, c)[rows]  # [n,T,H,W,C]
        n = rows.numel()
        mask = valid.reshape(b * a, t)[rows]  # [n, T]
        latest = x[:, 0]  # [n, H, W, C]
        if self.downsample > 1:
            d = self.downsample
            pooled = F.avg_pool2d(x.flatten(0, 1).permute(0, 3, 1, 2), d, ceil_mode=True)
            x = pooled.permute(0, 2, 3, 1).unflatten(0, (n, t))
        hs, ws = x.shape[2:4]
        tokens = x.permute(0, 2, 3, 1, 4)  # [n, H', W', T, C]
        emb = self.time_embed(timestamp_features(time_offset.reshape(b * a, t)[rows]))  # [n,T,C]
        tokens = self.token_mlp(tokens + emb[:, None, None])  # F_l' [n, H', W', T, C]
        nh, dh = self.heads, c // self.heads
        q = self.q(tokens[..., 0, :]).unflatten(-1, (nh, dh))  # [n, H', W', h, d]
        k, v = self.kv(tokens).unflatten(-1, (2, nh, dh)).unbind(-3)  # [n, H', W', T, h, d]
        score = torch.einsum("nyxhd,nyxthd->nyxht", q, k) / math.sqrt(dh)
        score = score.masked_fill(~mask[:, None, None, None, :], float("-inf"))
        attn = torch.softmax(score, -1)
        y = self.out(torch.einsum("nyxht,nyxthd->nyxhd", attn, v).flatten(-2))  # [n, H', W', C]
        if (hs, ws) != (h, w):
            y = F.interpolate(y.permute(0, 3, 1, 2), scale_factor=self.downsample, mode="bilinear")
            y = y[..., :h, :w].permute(0, 2, 3, 1)
        out = out.index_copy(0, rows, latest + y)
        return out.view(b, a, h, w, c).permute(0, 1, 4, 2, 3)  # [B, A, C, H, W]
