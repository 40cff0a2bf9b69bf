"""LiDAR feature extraction, part 2: the BEV backbone (PointPillars RPN, as OpenCOOD's
``BaseBEVBackbone``) → F_l (paper Sec. III-A).

Block i: a 3×3 conv with stride ``strides[i]`` (``channels[i-1] → channels[i]``) then
``layers[i]`` more 3×3 convs, each with BatchNorm + ReLU; its output is brought to a common
resolution by ``upsample_strides[i]`` (a transposed conv for ≥ 1, a strided conv for < 1); the
upsampled maps are concatenated and a 1×1 conv + BN + ReLU maps them to C channels. Every block's
output must land on the same grid: ``prod(strides[:i+1]) / upsample_strides[i]`` =
``out_stride`` for all i (checked), which is the fusion grid's stride w.r.t. the pillar grid.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn


def _conv_bn_relu(c_in: int, c_out: int, stride: int = 1, kernel: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(c_out, eps=1e-3, momentum=0.01),
        nn.ReLU(inplace=True),
    )


class BEVBackbone(nn.Module):
    """PointPillars RPN on BEV canvases.

    Args:
        in_channels: pillar feature channels of the canvas.
        out_channels: C of F_l.
        layers, strides, channels, upsample_strides, upsample_channels: per block (module
            docstring; ``ModelConfig.backbone_*`` / ``upsample_*``).
        out_stride: the output stride w.r.t. the canvas (``ModelConfig.backbone_out_stride``).

    ``forward(canvas [N, C_in, H_p, W_p]) -> F_l [N, C, ceil(H_p / out_stride), ceil(W_p /
    out_stride)]`` (channels_last layout); a strided conv rounds up, so an upsampled map may
    overshoot and is cropped.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        layers: Sequence[int],
        strides: Sequence[int],
        channels: Sequence[int],
        upsample_strides: Sequence[float],
        upsample_channels: Sequence[int],
        out_stride: int,
    ):
        super().__init__()
        n = len(layers)
        if not all(len(s) == n for s in (strides, channels, upsample_strides, upsample_channels)):
            raise ValueError(
                "backbone: layers, strides, channels and upsample_* need one entry each"
            )
        self.out_stride = out_stride
        self.blocks = nn.ModuleList()
        self.deblocks = nn.ModuleList()
        c_prev, total = in_channels, 1
        for i in range(n):
            total *= strides[i]
            if abs(total / upsample_strides[i] - out_stride) > 1e-9:
                raise ValueError(
                    f"backbone_out_stride: block {i} lands at stride {total}/"
                    f"{upsample_strides[i]:g} = {total / upsample_strides[i]:g}, not {out_stride}"
                )
            convs = [_conv_bn_relu(c_prev, channels[i], strides[i])]
            convs += [_conv_bn_relu(channels[i], channels[i]) for _ in range(layers[i])]
            self.blocks.append(nn.Sequential(*convs))
            u = upsample_strides[i]
            if u >= 1:
                k = int(round(u))
                up: nn.Module = nn.ConvTranspose2d(
                    channels[i], upsample_channels[i], k, stride=k, bias=False
                )
            else:
                k = int(round(1 / u))
                up = nn.Conv2d(channels[i], upsample_channels[i], k, stride=k, bias=False)
            self.deblocks.append(
                nn.Sequential(
                    up,
                    nn.BatchNorm2d(upsample_channels[i], eps=1e-3, momentum=0.01),
                    nn.ReLU(inplace=True),
                )
            )
            c_prev = channels[i]
        self.shrink = _conv_bn_relu(sum(upsample_channels), out_channels, kernel=1)
        # channels_last: oneDNN's convolutions on CPU run ~25% faster in NHWC here (C = 32..64).
        self.to(memory_format=torch.channels_last)

    def forward(self, canvas: torch.Tensor) -> torch.Tensor:
        h = -(-canvas.shape[-2] // self.out_stride)
        w = -(-canvas.shape[-1] // self.out_stride)
        x, ups = canvas.contiguous(memory_format=torch.channels_last), []
        for block, deblock in zip(self.blocks, self.deblocks, strict=True):
            x = block(x)
            u = deblock(x)
            ups.append(u[..., :h, :w])  # odd sizes: a transposed conv may overshoot by a cell
        return self.shrink(torch.cat(ups, 1))
