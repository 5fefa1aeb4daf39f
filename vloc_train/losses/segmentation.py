"""Segmentation loss: pixel cross-entropy with ``ignore_index``, plus the weighted training-only heads.

The training-only heads are PSPNet's auxiliary head (weight 0.4 in the PSPNet paper) and
BiSeNetV2's four booster heads (weight 1 each in the BiSeNetV2 paper); each adds
``aux_weight`` x its own cross-entropy.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import nn


class SegmentationLoss(nn.Module):
    """CE(main) + aux_weight * sum of CE(training-only head); optional per-class weights (e.g. inverse frequency)."""

    def __init__(self, ignore_index: int = 255, aux_weight: float = 0.4, class_weights: list[float] | None = None):
        super().__init__()
        self.ignore_index = ignore_index
        self.aux_weight = aux_weight
        self.register_buffer("class_weights", torch.tensor(class_weights, dtype=torch.float32) if class_weights else None)

    def _cross_entropy(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return F.cross_entropy(logits, target, weight=self.class_weights, ignore_index=self.ignore_index)

    def forward(self, logits: torch.Tensor, target: torch.Tensor,
                aux_logits: torch.Tensor | Mapping[str, torch.Tensor] | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``aux_logits``: one tensor (logged as ``aux``) or a dict name -> logits (logged under each name)."""
        main = self._cross_entropy(logits, target)
        parts = {"seg": main.detach()}
        total = main
        if aux_logits is None or self.aux_weight <= 0:
            return total, parts
        named = {"aux": aux_logits} if isinstance(aux_logits, torch.Tensor) else dict(aux_logits)
        for name, head_logits in named.items():
            if name in parts:
                raise ValueError(f"auxiliary output name {name!r} collides with the main loss")
            loss = self._cross_entropy(head_logits, target)
            total = total + self.aux_weight * loss
            parts[name] = loss.detach()
        return total, parts
