"""The IoU family of box-regression losses: IoU, GIoU, DIoU, CIoU and Wise-IoU v1/v2/v3.

Boxes are xyxy, paired element-wise (..., 4). ``paired_iou(kind=...)`` gives the metric
(IoU-like, higher is better); :func:`build_box_loss` gives a per-box loss module the
detection loss weights and sums. Wise-IoU follows Tong et al. 2023 (REFERENCE.md):

* v1: L = R * L_IoU, R = exp(centre distance^2 / (enclosing W^2 + H^2)*), * = detached;
* v2: L = beta^0.5 * L_v1 (monotonic focusing);
* v3: L = r * L_v1, r = beta / (delta * alpha^(beta - delta)) (non-monotonic focusing);

with beta = L_IoU* / mean(L_IoU) and the running mean initialised to 1 and updated in
training mode, before the loss, with momentum m.
"""

from __future__ import annotations

import math

import torch
from torch import nn

IOU_KINDS = ("iou", "giou", "diou", "ciou")
BOX_LOSSES = IOU_KINDS + ("wiou_v1", "wiou_v2", "wiou_v3")


def _geometry(pred: torch.Tensor, target: torch.Tensor, eps: float):
    pred_w, pred_h = pred[..., 2] - pred[..., 0], (pred[..., 3] - pred[..., 1]).clamp(min=eps)
    target_w, target_h = target[..., 2] - target[..., 0], (target[..., 3] - target[..., 1]).clamp(min=eps)
    inter_w = (torch.minimum(pred[..., 2], target[..., 2]) - torch.maximum(pred[..., 0], target[..., 0])).clamp(min=0)
    inter_h = (torch.minimum(pred[..., 3], target[..., 3]) - torch.maximum(pred[..., 1], target[..., 1])).clamp(min=0)
    intersection = inter_w * inter_h
    union = pred_w * pred_h + target_w * target_h - intersection + eps
    enclosing_w = torch.maximum(pred[..., 2], target[..., 2]) - torch.minimum(pred[..., 0], target[..., 0])
    enclosing_h = torch.maximum(pred[..., 3], target[..., 3]) - torch.minimum(pred[..., 1], target[..., 1])
    centre_dist2 = ((pred[..., 0] + pred[..., 2] - target[..., 0] - target[..., 2]) ** 2
                    + (pred[..., 1] + pred[..., 3] - target[..., 1] - target[..., 3]) ** 2) / 4
    return intersection / union, union, enclosing_w, enclosing_h, centre_dist2, (pred_w, pred_h, target_w, target_h)


def paired_iou(pred: torch.Tensor, target: torch.Tensor, kind: str = "iou", eps: float = 1e-7) -> torch.Tensor:
    """IoU / GIoU / DIoU / CIoU of paired xyxy boxes (..., 4) -> (...)."""
    if kind not in IOU_KINDS:
        raise ValueError(f"unknown IoU kind {kind!r}; choose from {', '.join(IOU_KINDS)}")
    iou, union, enclosing_w, enclosing_h, centre_dist2, (pred_w, pred_h, target_w, target_h) = _geometry(pred, target, eps)
    if kind == "iou":
        return iou
    if kind == "giou":
        enclosing_area = enclosing_w * enclosing_h + eps
        return iou - (enclosing_area - union) / enclosing_area
    diagonal2 = enclosing_w**2 + enclosing_h**2 + eps
    if kind == "diou":
        return iou - centre_dist2 / diagonal2
    aspect = (4 / math.pi**2) * (torch.atan(target_w / target_h) - torch.atan(pred_w / pred_h)) ** 2
    with torch.no_grad():
        alpha = aspect / (aspect - iou + (1 + eps))
    return iou - (centre_dist2 / diagonal2 + aspect * alpha)


def wiou_momentum(batches_per_epoch: int, epochs: int) -> float:
    """The Wise-IoU paper's momentum: the running mean forgets 95% of its start over the whole training."""
    return 1 - 0.05 ** (1 / max(batches_per_epoch * epochs, 1))


class IoULoss(nn.Module):
    """Per-box 1 - (IoU | GIoU | DIoU | CIoU)."""

    def __init__(self, kind: str = "ciou"):
        super().__init__()
        if kind not in IOU_KINDS:
            raise ValueError(f"unknown IoU loss {kind!r}; choose from {', '.join(IOU_KINDS)}")
        self.kind = kind

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return 1.0 - paired_iou(pred, target, self.kind)


class WiseIoULoss(nn.Module):
    """Wise-IoU v1 / v2 / v3 with its running mean of L_IoU (a buffer, saved in checkpoints)."""

    def __init__(self, version: int = 3, alpha: float = 1.9, delta: float = 3.0, momentum: float = 0.01, gamma: float = 0.5, eps: float = 1e-7):
        super().__init__()
        if version not in (1, 2, 3):
            raise ValueError(f"Wise-IoU version must be 1, 2 or 3, got {version}")
        if not 0 < momentum <= 1:
            raise ValueError(f"Wise-IoU momentum must be in (0, 1], got {momentum}")
        self.version, self.alpha, self.delta, self.momentum, self.gamma, self.eps = version, alpha, delta, momentum, gamma, eps
        self.register_buffer("iou_mean", torch.tensor(1.0))

    def focusing(self, iou_loss: torch.Tensor) -> torch.Tensor:
        """The gradient gain (1 for v1, beta^gamma for v2, r for v3), detached."""
        beta = iou_loss.detach() / self.iou_mean
        if self.version == 1:
            return torch.ones_like(beta)
        if self.version == 2:
            return beta**self.gamma
        return beta / (self.delta * torch.pow(torch.as_tensor(self.alpha, dtype=beta.dtype), beta - self.delta))

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        iou, _, enclosing_w, enclosing_h, centre_dist2, _ = _geometry(pred, target, self.eps)
        iou_loss = 1.0 - iou
        if self.training and iou_loss.numel() > 0:
            with torch.no_grad():
                self.iou_mean.mul_(1 - self.momentum).add_(self.momentum * iou_loss.detach().mean().to(self.iou_mean.dtype))
        distance_penalty = torch.exp(centre_dist2 / (enclosing_w**2 + enclosing_h**2 + self.eps).detach())
        return self.focusing(iou_loss) * distance_penalty * iou_loss


def build_box_loss(name: str = "ciou", alpha: float = 1.9, delta: float = 3.0, momentum: float = 0.01) -> nn.Module:
    """``ciou``, ``giou``, ``diou``, ``iou``, ``wiou_v1``, ``wiou_v2`` or ``wiou_v3`` -> per-box loss module."""
    if name in IOU_KINDS:
        return IoULoss(name)
    if name.startswith("wiou_v") and name in BOX_LOSSES:
        return WiseIoULoss(int(name[-1]), alpha=alpha, delta=delta, momentum=momentum)
    raise ValueError(f"unknown box loss {name!r}; choose from {', '.join(BOX_LOSSES)}")
