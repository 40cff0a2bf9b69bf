"""Compression and sharing (paper Sec. III-A): each agent compresses its F_t before sending it; the
ego decodes what it receives.

Encoder: 3×3 conv ``C → C/r`` + BN + ReLU (what goes on the wire, cast to ``share_dtype``);
decoder: 3×3 conv ``C/r → C`` + BN + ReLU, 3×3 conv ``C → C`` + BN + ReLU (OpenCOOD's
``NaiveCompressor``). With ``share_dtype="float16"`` the message is rounded to float16 in the
forward pass (straight-through gradient; saturating at ±65504, :func:`to_float16`, so bf16 or
float32 values beyond float16's range stay finite), so the model trains on what the receiver
really gets.

Bits per agent per frame: ``(C/r) · H · W · bits(share_dtype)`` for every present non-ego agent
(the whole dense message, no entropy coding); the ego's own feature is not transmitted (0 bits),
nor is a padded agent's.
"""

from __future__ import annotations

import torch
from torch import nn

_BITS = {"float16": 16, "float32": 32}
FLOAT16_MAX = 65504.0


def to_float16(msg: torch.Tensor) -> torch.Tensor:
    """What a receiver gets of ``msg`` sent as float16, back in ``msg``'s dtype: rounded to
    float16, saturating at ±65504 (the sender clamps what float16 cannot hold, so a large value
    under bf16 or float32 never turns into inf on the wire). NaN stays NaN."""
    # clamped in float32: bf16 cannot hold 65504 itself (it rounds it to 65536, beyond float16)
    return msg.float().clamp(-FLOAT16_MAX, FLOAT16_MAX).to(torch.float16).to(msg.dtype)


def _conv_bn_relu(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1, bias=False),
        nn.BatchNorm2d(c_out, eps=1e-3),
        nn.ReLU(inplace=True),
    )


class Compression(nn.Module):
    """``forward(F_t [B, A, C, H, W], agent_mask [B, A] bool) -> (features [B, A, C, H, W],
    bits [B, A] float64)``: agent 0 (the ego) passes through unchanged, every other present agent
    is encoded, rounded to ``share_dtype`` and decoded; padded agents come out as zeros.

    Args:
        channels: C.
        ratio: r (C divisible by r).
        share_dtype: ``"float16"`` or ``"float32"``, the dtype of the message.
    """

    def __init__(self, channels: int, ratio: int, share_dtype: str = "float16"):
        super().__init__()
        if channels % ratio:
            raise ValueError(f"ratio: must divide channels ({channels}), got {ratio}")
        if share_dtype not in _BITS:
            raise ValueError(f"share_dtype: expected one of {tuple(_BITS)}, got {share_dtype!r}")
        self.share_dtype = share_dtype
        self.wire_channels = channels // ratio
        self.encoder = _conv_bn_relu(channels, self.wire_channels)
        self.decoder = nn.Sequential(
            _conv_bn_relu(self.wire_channels, channels), _conv_bn_relu(channels, channels)
        )

    def bits(self, agent_mask: torch.Tensor, height: int, width: int) -> torch.Tensor:
        """``[B, A]`` float64 bits each agent sends per frame (module docstring)."""
        sends = agent_mask.bool().clone()
        sends[:, 0] = False
        per = float(self.wire_channels * height * width * _BITS[self.share_dtype])
        return sends.double() * per

    def forward(
        self, features: torch.Tensor, agent_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b, a, c, h, w = features.shape
        sends = agent_mask.bool().clone()
        sends[:, 0] = False
        rows = sends.reshape(-1).nonzero().squeeze(1)
        out = torch.where(
            agent_mask.bool()[..., None, None, None], features, features.new_zeros(())
        ).reshape(b * a, c, h, w)
        if rows.numel():
            msg = self.encoder(out[rows])  # [n, C/r, H, W]: what goes on the wire
            if self.share_dtype == "float16":
                msg = msg + (to_float16(msg) - msg).detach()
            out = out.index_copy(0, rows, self.decoder(msg))
        return out.view(b, a, c, h, w), self.bits(agent_mask, h, w)
