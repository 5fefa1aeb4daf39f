"""Segmentation loss: pixel cross-entropy with ``ignore_index``, plus the weighted auxiliary head (PSPNet 0.4)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class SegmentationLoss(nn.Module):
    """CE(main) + aux_weight * CE(aux); optional per-class weights (e.g. inverse frequency)."""

    def __init__(self, ignore_index: int = 255, aux_weight: float = 0.4, class_weights: list[float] | None = None):
        super().__init__()
        self.ignore_index = ignore_index
        self.aux_weight = aux_weight
        self.register_buffer("class_weights", torch.tensor(class_weights, dtype=torch.float32) if class_weights else None)

    def forward(self, logits: torch.Tensor, target: torch.Tensor, aux_logits: torch.Tensor | None = None):
        main = F.cross_entropy(logits, target, weight=self.class_weights, ignore_index=self.ignore_index)
        parts = {"seg": main.detach()}
        total = main
        if aux_logits is not None and self.aux_weight > 0:
            aux = F.cross_entropy(aux_logits, target, weight=self.class_weights, ignore_index=self.ignore_index)
            total = total + self.aux_weight * aux
            parts["aux"] = aux.detach()
        return total, parts
