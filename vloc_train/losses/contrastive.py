"""Contrastive loss (Hadsell, Chopra and LeCun 2006), as used by the Siamese loop-closure network.

The paper's formula uses Y = 0 for a similar pair and Y = 1 for a dissimilar one:

    L = (1 - Y) * 1/2 * D^2 + Y * 1/2 * max(0, m - D)^2

vloc's pair files use the opposite convention (label 1 = same place), so callers pass
``same_place`` labels and the conversion Y = 1 - same_place happens here, in one place.
"""

from __future__ import annotations

import torch
from torch import nn


def contrastive_loss(distance: torch.Tensor, same_place: torch.Tensor, margin: float = 1.0, reduction: str = "mean") -> torch.Tensor:
    """Hadsell et al.'s loss for pair distances ``D`` and vloc labels (1 = same place, 0 = different)."""
    if margin <= 0:
        raise ValueError(f"contrastive margin must be positive, got {margin}")
    same_place = same_place.to(distance.dtype)
    dissimilar = 1.0 - same_place  # the paper's Y
    per_pair = (1.0 - dissimilar) * 0.5 * distance**2 + dissimilar * 0.5 * torch.clamp(margin - distance, min=0.0) ** 2
    if reduction == "mean":
        return per_pair.mean()
    if reduction == "sum":
        return per_pair.sum()
    if reduction == "none":
        return per_pair
    raise ValueError(f"unknown reduction {reduction!r}; choose mean, sum or none")


class ContrastiveLoss(nn.Module):
    """Module form of :func:`contrastive_loss` with a configurable margin."""

    def __init__(self, margin: float = 1.0, reduction: str = "mean"):
        super().__init__()
        if margin <= 0:
            raise ValueError(f"contrastive margin must be positive, got {margin}")
        self.margin = margin
        self.reduction = reduction

    def forward(self, distance: torch.Tensor, same_place: torch.Tensor) -> torch.Tensor:
        return contrastive_loss(distance, same_place, self.margin, self.reduction)
