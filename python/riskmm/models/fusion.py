"""Multi-agent fusion (paper Sec. III-A, Eq. 2) and the paper's comparison set, one contract
(DESIGN §6):

    forward(features [B, A, C, H, W], agent_mask [B, A] bool, agent_is_cav [B, A] bool,
            time_offset [B, A] s) -> F_s [B, C, H, W]

``features`` are already in the ego frame (``warp_to_ego``); agent 0 is the ego (always taken as
present); ``time_offset`` is the age of each agent's message (its latest frame's
``agent_time_offset``). Every kind is a symmetric function of agents 1..A−1 (sums, maxes or a
softmax over them, the same weights for each), so the result does not depend on their order; a
masked agent's features and offsets are replaced by zeros on entry and it is excluded from every
max / softmax, so nothing of its inputs reaches the result. Kinds:

* ``none``: the ego's own feature (no cooperation; the "ego only" row).
* ``fcooper``: element-wise max over the present agents (F-Cooper's max-out fusion).
* ``riskmm``: Eq. 2 for the ego i = 0: per cell ``q_0 = MLP(F_0)``, ``k_j = MLP(F_j)``,
  ``v_j = MLP(F_j)``, ``F_s = F_0 + Out(Σ_j softmax_j(q_0 · W_0j · k_j / √d) v_j)`` per head, with
  ``W_0j = diag(softplus(MLP([F_0, F_j])))`` per cell: the learned spatial importance of agent
  j's feature at that cell to the ego (a diagonal bilinear form per cell, so it is cheap).
* ``v2xvit``: V2X-ViT's heterogeneous multi-agent self-attention: a delay-aware positional
  encoding (sinusoid of the message age → linear) added to each agent's feature, node-type
  specific q/k/v projections (CAV / infrastructure), edge-type specific attention and message
  matrices per head (ego type → agent type), softmax over agents per cell, output projection +
  residual + a per-cell FFN. V2X-ViT's spatial multi-scale window attention is left out: every
  kind here shares the same backbone for spatial context, so the comparison isolates the
  agent-fusion rule.
* ``ffnet``: FFNet's feature flow: each non-ego agent's feature is extrapolated to the ego's time
  by a predicted first-order feature flow, ``F̂_j = F_j + Δt_j · G(F_j)`` (G: 3×3 conv + ReLU +
  1×1 conv, per second), then ``F_s = F_0 + Conv1×1([F_0, max_j F̂_j])`` (FFNet fuses the
  compensated feature with the vehicle's by concatenation + conv; the max makes that
  order-invariant for several agents; zeros when no other agent is present). G is trained through
  the task losses (FFNet's self-supervised flow pre-training is not reproduced).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from riskmm.models.temporal_fusion import timestamp_features


def _present(features: torch.Tensor, agent_mask: torch.Tensor, time_offset: torch.Tensor):
    """The ego forced present; masked agents' features and offsets zeroed (blindness)."""
    mask = agent_mask.bool().clone()
    mask[:, 0] = True
    x = torch.where(mask[..., None, None, None], features, features.new_zeros(()))
    dt = torch.where(mask, time_offset.to(features.dtype), features.new_zeros(()))
    return x, mask, dt


def _mlp1x1(c_in: int, c_hidden: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_hidden, 1), nn.ReLU(inplace=True), nn.Conv2d(c_hidden, c_out, 1)
    )


def _per_agent(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Applies a [N, C, H, W] module to [B, A, C, H, W]."""
    b, a = x.shape[:2]
    return module(x.flatten(0, 1)).unflatten(0, (b, a))


def _attend(score: torch.Tensor, mask: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Softmax over agents per cell and head. score [B, A, h, H, W], mask [B, A],
    v [B, A, h, d, H, W] -> [B, h·d, H, W]."""
    score = score.masked_fill(~mask[:, :, None, None, None], float("-inf"))
    attn = torch.softmax(score, 1)
    return (attn[:, :, :, None] * v).sum(1).flatten(1, 2)


class NoFusion(nn.Module):
    """``none``: ``F_s = F_0`` (module docstring)."""

    # Reads the ego alone: RiskMM then never encodes the other agents' clouds.
    ego_only = True

    def __init__(self, channels: int):
        super().__init__()
        self.channels = channels

    def forward(self, features, agent_mask, agent_is_cav, time_offset):
        return features[:, 0]


class MaxFusion(nn.Module):
    """``fcooper``: element-wise max over the present agents (module docstring)."""

    def __init__(self, channels: int):
        super().__init__()
        self.channels = channels

    def forward(self, features, agent_mask, agent_is_cav, time_offset):
        x, mask, _ = _present(features, agent_mask, time_offset)
        return x.masked_fill(~mask[..., None, None, None], float("-inf")).amax(1)


class RiskMMFusion(nn.Module):
    """``riskmm``: Eq. 2 with a learned per-cell spatial importance W_0j (module docstring).

    Args:
        channels: C; heads: attention heads (C divisible by heads).
    """

    def __init__(self, channels: int, heads: int = 4):
        super().__init__()
        if channels % heads:
            raise ValueError(f"heads: must divide channels ({channels}), got {heads}")
        self.heads = heads
        self.q = _mlp1x1(channels, channels, channels)
        self.kv = _mlp1x1(channels, channels, 2 * channels)
        self.importance = _mlp1x1(2 * channels, channels, channels)
        self.out = nn.Conv2d(channels, channels, 1)

    def forward(self, features, agent_mask, agent_is_cav, time_offset):
        x, mask, _ = _present(features, agent_mask, time_offset)
        b, a, c, h, w = x.shape
        nh, dh = self.heads, c // self.heads
        ego = x[:, 0]
        q = self.q(ego).view(b, 1, nh, dh, h, w)
        k, v = _per_agent(self.kv, x).view(b, a, 2, nh, dh, h, w).unbind(2)
        pair = torch.cat([ego[:, None].expand(-1, a, -1, -1, -1), x], 2)  # [B, A, 2C, H, W]
        wij = F.softplus(_per_agent(self.importance, pair)).view(b, a, nh, dh, h, w)
        score = (q * wij * k).sum(3) / math.sqrt(dh)  # [B, A, h, H, W]
        return ego + self.out(_attend(score, mask, v))


class V2XViTFusion(nn.Module):
    """``v2xvit``: heterogeneous, delay-aware attention across agents (module docstring).

    Args:
        channels: C; heads: attention heads (C divisible by heads).
    """

    def __init__(self, channels: int, heads: int = 4):
        super().__init__()
        if channels % heads:
            raise ValueError(f"heads: must divide channels ({channels}), got {heads}")
        self.heads = heads
        dh = channels // heads
        self.delay_embed = nn.Linear(8, channels)
        # Node types 0 = CAV, 1 = infrastructure: one projection each.
        self.qkv = nn.ModuleList([nn.Conv2d(channels, 3 * channels, 1) for _ in range(2)])
        # Edge types (ego type, agent type): 4 attention and message matrices per head.
        self.w_att = nn.Parameter(torch.eye(dh).repeat(4, heads, 1, 1))  # [4, h, d, d]
        self.w_msg = nn.Parameter(torch.eye(dh).repeat(4, heads, 1, 1))
        self.out = nn.Conv2d(channels, channels, 1)
        self.ffn = _mlp1x1(channels, 2 * channels, channels)

    def forward(self, features, agent_mask, agent_is_cav, time_offset):
        x, mask, dt = _present(features, agent_mask, time_offset)
        b, a, c, h, w = x.shape
        nh, dh = self.heads, c // self.heads
        x = x + self.delay_embed(timestamp_features(dt))[..., None, None]
        infra = ~agent_is_cav.bool() & mask  # masked agents count as CAVs (they are excluded)
        qkv = torch.where(
            infra[..., None, None, None], _per_agent(self.qkv[1], x), _per_agent(self.qkv[0], x)
        ).view(b, a, 3, nh, dh, h, w)
        q = qkv[:, 0, 0]  # the ego's query [B, h, d, H, W]
        k, v = qkv[:, :, 1], qkv[:, :, 2]  # [B, A, h, d, H, W]
        edge = 2 * infra[:, :1].long() + infra.long()  # [B, A] in 0..3
        w_att, w_msg = self.w_att[edge], self.w_msg[edge]  # [B, A, h, d, d]
        kt = torch.einsum("bahde,baheyx->bahdyx", w_att, k)
        score = (q[:, None] * kt).sum(3) / math.sqrt(dh)  # [B, A, h, H, W]
        msg = torch.einsum("bahde,baheyx->bahdyx", w_msg, v)
        y = x[:, 0] + self.out(_attend(score, mask, msg))
        return y + self.ffn(y)


class FFNetFusion(nn.Module):
    """``ffnet``: feature-flow extrapolation over the message age, then fusion (module
    docstring).

    Args:
        channels: C.
    """

    def __init__(self, channels: int):
        super().__init__()
        self.flow = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 1),
        )
        self.fuse = nn.Conv2d(2 * channels, channels, 1)

    def forward(self, features, agent_mask, agent_is_cav, time_offset):
        x, mask, dt = _present(features, agent_mask, time_offset)
        b, a, c, h, w = x.shape
        ego = x[:, 0]
        others = mask[:, 1:]
        rows = others.reshape(-1).nonzero().squeeze(1)
        best = ego.new_zeros(b, c, h, w)
        if rows.numel():
            f = x[:, 1:].reshape(b * (a - 1), c, h, w)[rows]
            age = dt[:, 1:].reshape(-1)[rows]
            f = f + age[:, None, None, None] * self.flow(f)  # F̂_j [n, C, H, W]
            ext = ego.new_full((b * (a - 1), c, h, w), float("-inf")).index_copy(0, rows, f)
            ext = ext.view(b, a - 1, c, h, w).amax(1)
            best = torch.where(others.any(1)[:, None, None, None], ext, best)
        return ego + self.fuse(torch.cat([ego, best], 1))


def build_fusion(kind: str, channels: int, **kw) -> nn.Module:
    """The fusion module of ``kind`` ∈ {"none", "fcooper", "v2xvit", "ffnet", "riskmm"}.

    Keyword arguments: ``heads`` (attention kinds ``riskmm``, ``v2xvit``; default 4); others are
    refused so a typo does not pass silently."""
    heads = kw.pop("heads", 4)
    if kw:
        raise ValueError(f"build_fusion: unknown keyword {sorted(kw)[0]!r}")
    if kind == "none":
        return NoFusion(channels)
    if kind == "fcooper":
        return MaxFusion(channels)
    if kind == "riskmm":
        return RiskMMFusion(channels, heads)
    if kind == "v2xvit":
        return V2XViTFusion(channels, heads)
    if kind == "ffnet":
        return FFNetFusion(channels)
    raise ValueError(
        f"kind: expected one of ('none', 'fcooper', 'v2xvit', 'ffnet', 'riskmm'), got {kind!r}"
    )
