"""The YOLOv8 detection loss: TaskAlignedAssigner + BCE classes + IoU-family box loss + DFL.

Targets come as one (M, 6) tensor per batch: ``image_index, class, cx, cy, w, h`` with
box coordinates normalised to the input image (the datamodule's collate output).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from vloc_train.losses.iou import WiseIoULoss, build_box_loss, paired_iou
from vloc_train.models.box_ops import xywh_to_xyxy
from vloc_train.models.yolov8 import boxes_to_distances, distances_to_boxes, make_anchors


class TaskAlignedAssigner(nn.Module):
    """TOOD's task-aligned assignment (Feng et al. 2021) as YOLOv8 uses it.

    Alignment t = s^alpha * IoU^beta over anchors whose centre lies inside the ground
    truth; the ``topk`` best anchors per ground truth are positives; an anchor claimed by
    several ground truths keeps the one it overlaps most. Target scores are the one-hot
    class scaled by the normalised alignment.
    """

    def __init__(self, topk: int = 10, num_classes: int = 80, alpha: float = 0.5, beta: float = 6.0, eps: float = 1e-9):
        super().__init__()
        self.topk, self.num_classes, self.alpha, self.beta, self.eps = topk, num_classes, alpha, beta, eps

    @torch.no_grad()
    def forward(
        self,
        pred_scores: torch.Tensor,  # (B, A, C) sigmoid
        pred_boxes: torch.Tensor,  # (B, A, 4) xyxy, pixels
        anchor_points: torch.Tensor,  # (A, 2) pixels
        gt_labels: torch.Tensor,  # (B, M, 1)
        gt_boxes: torch.Tensor,  # (B, M, 4) xyxy, pixels
        gt_mask: torch.Tensor,  # (B, M, 1) 1 where a real ground truth
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns target boxes (B, A, 4), target scores (B, A, C), foreground mask (B, A)."""
        batch, anchors, _ = pred_scores.shape
        max_boxes = gt_boxes.shape[1]
        if max_boxes == 0:
            return torch.zeros_like(pred_boxes), torch.zeros_like(pred_scores), torch.zeros(batch, anchors, dtype=torch.bool, device=pred_scores.device)

        # Anchor centres strictly inside each ground truth: (B, M, A)
        left_top = anchor_points[None, None] - gt_boxes[:, :, None, :2]
        right_bottom = gt_boxes[:, :, None, 2:] - anchor_points[None, None]
        inside = torch.cat((left_top, right_bottom), -1).amin(-1) > self.eps
        candidate = inside & gt_mask.bool()

        labels = gt_labels.long().squeeze(-1).clamp(0, self.num_classes - 1)  # (B, M)
        batch_index = torch.arange(batch, device=labels.device)[:, None].expand(-1, max_boxes)
        class_scores = pred_scores[batch_index, :, labels]  # (B, M, A)
        overlaps = torch.zeros(batch, max_boxes, anchors, dtype=pred_boxes.dtype, device=pred_boxes.device)
        pairs_gt = gt_boxes[:, :, None, :].expand(-1, -1, anchors, -1)[candidate]
        pairs_pred = pred_boxes[:, None, :, :].expand(-1, max_boxes, -1, -1)[candidate]
        overlaps[candidate] = paired_iou(pairs_pred, pairs_gt, "ciou").clamp(min=0).to(overlaps.dtype)
        alignment = class_scores.pow(self.alpha) * overlaps.pow(self.beta) * candidate

        # Top-k anchors per ground truth
        # As in the reference, top-k membership ignores the metric's value: early in training
        # every alignment is ~0 and the in-box anchors must still become positives.
        topk_index = alignment.topk(min(self.topk, anchors), dim=-1).indices
        topk_mask = torch.zeros_like(alignment, dtype=torch.bool).scatter_(-1, topk_index, True)
        positive = topk_mask & candidate  # (B, M, A)

        # An anchor claimed by several ground truths keeps the most-overlapping one.
        claims = positive.sum(1)  # (B, A)
        if (claims > 1).any():
            best_gt = overlaps.argmax(1)  # (B, A)
            best_mask = F.one_hot(best_gt, max_boxes).permute(0, 2, 1).bool()
            positive = torch.where((claims > 1)[:, None, :], best_mask & candidate, positive)
        foreground = positive.any(1)  # (B, A)
        assigned_gt = positive.float().argmax(1)  # (B, A)

        flat_index = assigned_gt + batch_index[:, :1] * max_boxes
        target_labels = labels.flatten()[flat_index]  # (B, A)
        target_boxes = gt_boxes.reshape(-1, 4)[flat_index]  # (B, A, 4)
        target_scores = F.one_hot(target_labels, self.num_classes).to(pred_scores.dtype) * foreground[..., None]

        # Normalise: the best-aligned anchor of each gt gets that gt's best IoU as its target score.
        alignment = alignment * positive
        best_alignment = alignment.amax(-1, keepdim=True)
        best_overlap = (overlaps * positive).amax(-1, keepdim=True)
        normalised = (alignment * best_overlap / (best_alignment + self.eps)).amax(1)  # (B, A)
        return target_boxes, target_scores * normalised[..., None], foreground


class DetectionLoss(nn.Module):
    """YOLOv8 loss over the head's raw maps. Returns (total * batch, detached [box, cls, dfl]).

    ``reg_max = 0`` is the head that predicts the four ltrb distances directly (YOLOv6 v3.0 N):
    the maps carry 4 box channels instead of 4 x reg_max DFL logits and the DFL term is zero.
    """

    part_names = ("box_loss", "cls_loss", "dfl_loss")

    def __init__(
        self,
        num_classes: int,
        strides: tuple[int, ...],
        reg_max: int = 16,
        box_loss: str = "ciou",
        box_gain: float = 7.5,
        cls_gain: float = 0.5,
        dfl_gain: float = 1.5,
        topk: int = 10,
        assigner_alpha: float = 0.5,
        assigner_beta: float = 6.0,
        wiou_alpha: float = 1.9,
        wiou_delta: float = 3.0,
        wiou_momentum: float = 0.01,
    ):
        super().__init__()
        self.num_classes, self.strides, self.reg_max = num_classes, tuple(strides), reg_max
        self.box_channels = 4 * reg_max if reg_max else 4
        self.box_gain, self.cls_gain, self.dfl_gain = box_gain, cls_gain, dfl_gain
        self.box_loss = build_box_loss(box_loss, alpha=wiou_alpha, delta=wiou_delta, momentum=wiou_momentum)
        self.assigner = TaskAlignedAssigner(topk, num_classes, assigner_alpha, assigner_beta)

    def set_wiou_momentum(self, momentum: float) -> None:
        if isinstance(self.box_loss, WiseIoULoss):
            self.box_loss.momentum = momentum

    @staticmethod
    def pad_targets(targets: torch.Tensor, batch: int, scale: torch.Tensor) -> torch.Tensor:
        """(M, 6) normalised targets -> (B, max per image, 5): class, x1, y1, x2, y2 in pixels."""
        if targets.numel() == 0:
            return torch.zeros(batch, 0, 5, device=targets.device)
        image_index = targets[:, 0].long()
        counts = torch.bincount(image_index, minlength=batch)
        padded = torch.zeros(batch, int(counts.max()), 5, device=targets.device)
        for image in range(batch):
            rows = targets[image_index == image]
            if len(rows):
                padded[image, : len(rows), 0] = rows[:, 1]
                padded[image, : len(rows), 1:] = xywh_to_xyxy(rows[:, 2:6] * scale)
        return padded

    def dfl(self, distribution: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Distribution focal loss: cross-entropy to the two bins around each target distance."""
        left = target.long()
        right = left + 1
        weight_left = right - target
        weight_right = 1 - weight_left
        logits = distribution.reshape(-1, self.reg_max)
        loss_left = F.cross_entropy(logits, left.reshape(-1), reduction="none").view(left.shape)
        loss_right = F.cross_entropy(logits, right.reshape(-1), reduction="none").view(left.shape)
        return (loss_left * weight_left + loss_right * weight_right).mean(-1, keepdim=True)

    def forward(self, raw: list[torch.Tensor], targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        batch = raw[0].shape[0]
        device, dtype = raw[0].device, raw[0].dtype
        # (B, A, channels) read in the maps' own memory order: a channels-last map (the training layout) is
        # NHWC memory, so its (B, H*W, channels) is a view and the concatenation a plain copy; an NCHW map
        # is transposed once. (Concatenating (B, channels, H*W) first, then transposing, copied twice.)
        channels = self.box_channels + self.num_classes
        flat = torch.cat([x.permute(0, 2, 3, 1).reshape(batch, -1, channels) for x in raw], 1)
        box_logits, class_logits = flat.split((self.box_channels, self.num_classes), 2)
        box_logits = box_logits.contiguous()  # (B, A, 4 * reg_max), or (B, A, 4) distances
        class_logits = class_logits.contiguous()  # (B, A, C)

        image_size = torch.tensor(raw[0].shape[2:], device=device, dtype=dtype) * self.strides[0]  # (h, w)
        anchor_points, anchor_strides = make_anchors([tuple(x.shape[2:]) for x in raw], list(self.strides), device, dtype)
        scale = image_size[[1, 0, 1, 0]]
        gt = self.pad_targets(targets.to(dtype), batch, scale)
        gt_labels, gt_boxes = gt[..., :1], gt[..., 1:]
        gt_mask = gt_boxes.sum(-1, keepdim=True) > 0

        if self.reg_max:
            probabilities = box_logits.view(batch, -1, 4, self.reg_max).softmax(-1)
            distances = (probabilities * torch.arange(self.reg_max, device=device, dtype=dtype)).sum(-1)
        else:
            distances = box_logits  # ltrb in grid units, predicted directly
        pred_boxes = distances_to_boxes(distances, anchor_points)  # grid units

        target_boxes, target_scores, foreground = self.assigner(
            class_logits.detach().sigmoid(), (pred_boxes.detach() * anchor_strides).to(gt_boxes.dtype),
            anchor_points * anchor_strides, gt_labels, gt_boxes, gt_mask,
        )
        target_scores_sum = target_scores.sum().clamp(min=1)
        loss_cls = F.binary_cross_entropy_with_logits(class_logits, target_scores.to(dtype), reduction="none").sum() / target_scores_sum

        loss_box = torch.zeros((), device=device)
        loss_dfl = torch.zeros((), device=device)
        if foreground.any():
            target_boxes = target_boxes / anchor_strides
            weight = target_scores.sum(-1)[foreground].unsqueeze(-1)
            per_box = self.box_loss(pred_boxes[foreground], target_boxes[foreground]).unsqueeze(-1)
            loss_box = (per_box * weight).sum() / target_scores_sum
            if self.reg_max:
                target_distances = boxes_to_distances(anchor_points, target_boxes, self.reg_max - 1 - 0.01)
                loss_dfl = (self.dfl(box_logits[foreground], target_distances[foreground]) * weight).sum() / target_scores_sum
        parts = torch.stack((loss_box * self.box_gain, loss_cls * self.cls_gain, loss_dfl * self.dfl_gain))
        return parts.sum() * batch, parts.detach()
