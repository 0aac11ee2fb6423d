"""The segmentation network: a small U-Net-style encoder-decoder, trained from scratch.

    UNet(in_channels, classes, channels=(12, 24, 48, 96, 192))
    x (B, in_channels, H, W) float32 -> logits (B, classes, H, W)

A stride-2 3x3 conv stem halves the resolution first; then the encoder has one stage per
entry of `channels` (two 3x3 conv + BatchNorm + ReLU, a 2x2 max-pool between stages), the
decoder mirrors it with 2x2 transposed convs and skip connections, a 1x1 conv gives the class
logits at half resolution and they are resized (bilinear) to the input's size. The stem
makes it ~3x cheaper than a U-Net working at full resolution (CPU training time is the
budget here), for edges at half resolution. Any H and W work: the stem's output is padded to
a multiple of 2^(stages - 1) and the logits cropped back. With the default widths it has
~1.1 M parameters. No pretrained weights (there is no network to download them from).

Input normalisation (see `prepare_input`): RGB scaled to [0, 1] and standardised with fixed
per-channel statistics; rgbd adds the depth in meters (centred on DEPTH_MEAN_M, 0 where no
return) and the share of valid depth.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

RGB_MEAN = (0.45, 0.42, 0.40)
RGB_STD = (0.25, 0.25, 0.25)
DEPTH_MEAN_M, DEPTH_STD_M = 0.6, 0.2


def _stage(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class UNet(nn.Module):
    def __init__(self, in_channels: int, classes: int, channels: list[int] | tuple[int, ...]):
        super().__init__()
        c = channels[0]
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, c, 3, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(c),
            nn.ReLU(inplace=True),
        )
        self.down = nn.ModuleList()
        for width in channels:
            self.down.append(_stage(c, width))
            c = width
        self.up = nn.ModuleList()
        self.merge = nn.ModuleList()
        for width in reversed(channels[:-1]):
            self.up.append(nn.ConvTranspose2d(c, width, 2, stride=2))
            self.merge.append(_stage(2 * width, width))
            c = width
        self.head = nn.Conv2d(c, classes, 1)
        self.multiple = 2 ** (len(channels) - 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        x = self.stem(x)
        h, w = x.shape[-2:]
        m = self.multiple
        pad_h, pad_w = (-h) % m, (-w) % m
        if pad_h or pad_w:
            x = F.pad(x, (0, pad_w, 0, pad_h), mode="replicate")
        skips = []
        for i, stage in enumerate(self.down):
            if i:
                x = F.max_pool2d(x, 2)
            x = stage(x)
            skips.append(x)
        for up, merge, skip in zip(self.up, self.merge, reversed(skips[:-1]), strict=True):
            x = merge(torch.cat([up(x), skip], 1))
        logits = self.head(x)[..., :h, :w]
        return F.interpolate(logits, size=size, mode="bilinear", align_corners=False)


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def prepare_input(
    rgb: torch.Tensor, depth: torch.Tensor | None = None, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """Network input from rgb (B, 3, H, W) float in [0, 1] and, for rgbd, depth (B, H, W)
    meters (0 = no return) and valid (B, H, W) share of valid depth in [0, 1]."""
    mean = torch.tensor(RGB_MEAN, dtype=rgb.dtype, device=rgb.device).view(1, 3, 1, 1)
    std = torch.tensor(RGB_STD, dtype=rgb.dtype, device=rgb.device).view(1, 3, 1, 1)
    x = (rgb - mean) / std
    if depth is None:
        return x
    d = torch.where(depth > 0, (depth - DEPTH_MEAN_M) / DEPTH_STD_M, torch.zeros_like(depth))
    return torch.cat([x, d[:, None], valid[:, None]], 1)
