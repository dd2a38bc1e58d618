"""A tiny fully-convolutional U-Net over two-layer range images (torch; imported only where used).

Input (B,6,H,W) (see `range_image`), output (B,2,5,H,W) attribute logits of the near and the far
layer. Azimuth wraps around, so every 3x3 convolution pads the width circularly and the height
with zeros. One stride-2 level per extra width in `channels`, additive skips (cheaper than
concatenation at full resolution); 88.5k parameters (350 kB) at the default widths.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

NUM_CLASSES = 5


class _Block(nn.Module):
    """3x3 conv (circular in width) + batch norm + ReLU."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=(1, 0), bias=False)  # zeros in height
        self.bn = nn.BatchNorm2d(c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(F.pad(x, (1, 1, 0, 0), mode="circular"))))


class RangeUNet(nn.Module):
    """channels: widths of the full, 1/2, 1/4, ... resolution levels; layers: range-image layers."""

    def __init__(self, in_channels: int = 6, channels: tuple[int, ...] = (8, 16, 32, 64), layers: int = 2):
        super().__init__()
        self.channels, self.layers = tuple(channels), layers
        self.stem = _Block(in_channels, channels[0])
        self.down = nn.ModuleList(nn.Sequential(_Block(a, b, stride=2), _Block(b, b))
                                  for a, b in zip(channels[:-1], channels[1:]))
        self.lateral = nn.ModuleList(nn.Conv2d(b, a, 1) for a, b in zip(channels[:-1], channels[1:]))
        self.up = nn.ModuleList(_Block(a, a) for a in channels[:-1])
        self.head = nn.Conv2d(channels[0], layers * NUM_CLASSES, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        step = 2 ** (len(self.channels) - 1)
        if x.dim() != 4 or x.shape[2] % step or x.shape[3] % step:
            raise ValueError(f"expected (B,C,H,W) with H and W multiples of {step}, got {tuple(x.shape)}")
        skips = [self.stem(x)]
        for down in self.down:
            skips.append(down(skips[-1]))
        y = skips.pop()
        for level in reversed(range(len(skips))):
            skip = skips[level]
            y = self.up[level](skip + F.interpolate(self.lateral[level](y), size=skip.shape[2:], mode="nearest"))
        out = self.head(y)
        return out.view(out.shape[0], self.layers, NUM_CLASSES, *out.shape[2:])
