"""Data augmentation of a training batch: left-right flips, small crops, colour jitter.

Every random number comes from the caller's torch.Generator (seeded per epoch by the training
loop), and the same numbers are drawn whatever the options, so a run is reproducible and a
resumed run sees the same frames as an uninterrupted one.

A crop keeps U(crop, 1) of each side at a random place and is resampled back to the batch's
size (bilinear for RGB, nearest for depth, labels and weights), flipped with it; colour jitter
scales brightness, contrast and saturation by U(1 - jitter, 1 + jitter) each.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from training.config import AugmentConfig

_GRAY = (0.299, 0.587, 0.114)


def augment(
    batch: dict[str, torch.Tensor], config: AugmentConfig, g: torch.Generator
) -> dict[str, torch.Tensor]:
    """batch: rgb (B, 3, H, W) float in [0, 1], depth and valid (B, H, W) float, target
    (B, H, W) int64, weight (B, H, W) float. Returns a new dict of the same shapes."""
    rgb = batch["rgb"]
    n = rgb.shape[0]
    u = torch.rand((n, 7), generator=g)
    flip = torch.where((u[:, 0] < 0.5) & config.flip, -1.0, 1.0)
    scale = config.crop + (1.0 - config.crop) * u[:, 1]
    cx = (1.0 - scale) * (2.0 * u[:, 2] - 1.0)
    cy = (1.0 - scale) * (2.0 * u[:, 3] - 1.0)
    out = dict(batch)
    if config.flip or config.crop < 1.0:
        theta = torch.zeros((n, 2, 3))
        theta[:, 0, 0] = scale * flip
        theta[:, 0, 2] = cx
        theta[:, 1, 1] = scale
        theta[:, 1, 2] = cy
        grid = F.affine_grid(theta.to(rgb.dtype), list(rgb.shape), align_corners=False)
        grid = grid.to(rgb.device)

        def warp(x: torch.Tensor, mode: str) -> torch.Tensor:
            return F.grid_sample(x, grid, mode=mode, padding_mode="border", align_corners=False)

        out["rgb"] = warp(rgb, "bilinear")
        others = torch.stack(
            [batch["depth"], batch["valid"], batch["target"].to(rgb.dtype), batch["weight"]], 1
        )
        depth, valid, target, weight = warp(others, "nearest").unbind(1)
        out.update(depth=depth, valid=valid, target=target.round().long(), weight=weight)
    if config.jitter > 0:
        j = config.jitter
        b, c, s = ((1.0 - j) + 2.0 * j * u[:, k].to(rgb.device).view(n, 1, 1, 1) for k in (4, 5, 6))
        x = out["rgb"] * b
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        x = (x - mean) * c + mean
        gray = (x * torch.tensor(_GRAY, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)).sum(
            1, keepdim=True
        )
        out["rgb"] = (gray + (x - gray) * s).clamp(0.0, 1.0)
    return out
