"""Box conversions, pairwise IoU and NMS (hard and Gaussian soft-NMS) in torch.

The runtime has numpy twins in ``vloc_runtime.detection``; a parity test keeps them equal.
:func:`box_iou` here is the project's only torch box IoU: the validation post-processing
(soft-NMS, the multi-task module's matching) runs on the network's output tensors where they
are (GPU included), which the numpy one cannot. Everything on numpy arrays (mAP, the runtime)
uses ``vloc_runtime.detection.box_iou``.
"""

from __future__ import annotations

import torch
import torchvision


def xywh_to_xyxy(boxes: torch.Tensor) -> torch.Tensor:
    """(cx, cy, w, h) -> (x1, y1, x2, y2); any leading shape."""
    centre, size = boxes[..., :2], boxes[..., 2:4]
    return torch.cat((centre - size / 2, centre + size / 2), -1)


def xyxy_to_xywh(boxes: torch.Tensor) -> torch.Tensor:
    """(x1, y1, x2, y2) -> (cx, cy, w, h); any leading shape."""
    return torch.cat(((boxes[..., :2] + boxes[..., 2:4]) / 2, boxes[..., 2:4] - boxes[..., :2]), -1)


def box_area(boxes: torch.Tensor) -> torch.Tensor:
    return (boxes[..., 2] - boxes[..., 0]).clamp(min=0) * (boxes[..., 3] - boxes[..., 1]).clamp(min=0)


def box_iou(boxes_a: torch.Tensor, boxes_b: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """Pairwise IoU of xyxy boxes: (N, 4) x (M, 4) -> (N, M)."""
    top_left = torch.maximum(boxes_a[:, None, :2], boxes_b[None, :, :2])
    bottom_right = torch.minimum(boxes_a[:, None, 2:], boxes_b[None, :, 2:])
    intersection = (bottom_right - top_left).clamp(min=0).prod(-1)
    return intersection / (box_area(boxes_a)[:, None] + box_area(boxes_b)[None, :] - intersection + eps)


def nms(boxes_xyxy: torch.Tensor, scores: torch.Tensor, iou_threshold: float = 0.7) -> torch.Tensor:
    """Indices kept by standard NMS, by decreasing score (torchvision's kernel)."""
    return torchvision.ops.nms(boxes_xyxy, scores, iou_threshold)


def soft_nms(
    boxes_xyxy: torch.Tensor, scores: torch.Tensor, sigma: float = 0.5, score_threshold: float = 0.001
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gaussian soft-NMS (Bodla et al. 2017): decay s_i by exp(-IoU(M, b_i)^2 / sigma) instead of removing.

    Returns (kept indices, their decayed scores), by decreasing decayed score; boxes whose
    score falls below ``score_threshold`` are dropped.
    """
    remaining = torch.arange(len(scores), device=scores.device)
    current = scores.clone().float()
    kept, kept_scores = [], []
    ious = box_iou(boxes_xyxy.float(), boxes_xyxy.float())
    while remaining.numel() > 0:
        best = int(torch.argmax(current[remaining]))
        index = remaining[best]
        if current[index] < score_threshold:
            break
        kept.append(index)
        kept_scores.append(current[index].clone())
        remaining = torch.cat((remaining[:best], remaining[best + 1 :]))
        if remaining.numel() == 0:
            break
        current[remaining] *= torch.exp(-(ious[index, remaining] ** 2) / sigma)
        remaining = remaining[current[remaining] >= score_threshold]
    if not kept:
        return torch.zeros(0, dtype=torch.long, device=scores.device), torch.zeros(0, device=scores.device)
    return torch.stack(kept), torch.stack(kept_scores)


def batched_nms(
    boxes_xyxy: torch.Tensor, scores: torch.Tensor, class_ids: torch.Tensor, iou_threshold: float = 0.7, soft: bool = False, sigma: float = 0.5
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-class NMS. Returns (kept indices, kept scores) sorted by score."""
    if boxes_xyxy.numel() == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes_xyxy.device), scores[:0]
    # Offsetting boxes per class by the coordinate span keeps classes apart in one pass.
    # (torchvision.ops.batched_nms offsets by max + 1, which lets classes overlap when boxes
    # reach negative coordinates, so it is not used.)
    offsets = class_ids.to(boxes_xyxy.dtype)[:, None] * (boxes_xyxy.max() - boxes_xyxy.min() + 1)
    if not soft:
        keep = torchvision.ops.nms((boxes_xyxy + offsets).float(), scores.float(), iou_threshold)
        return keep, scores[keep]
    keep, new_scores = soft_nms(boxes_xyxy + offsets, scores, sigma)
    order = torch.argsort(new_scores, descending=True)
    return keep[order], new_scores[order]


def postprocess_predictions(
    predictions: torch.Tensor,
    conf_threshold: float = 0.25,
    iou_threshold: float = 0.7,
    max_detections: int = 300,
    soft: bool = False,
    sigma: float = 0.5,
) -> list[torch.Tensor]:
    """Decoded (N, 4 + nc, A) predictions -> per image (K, 6) tensors: x1, y1, x2, y2, score, class.

    One class per anchor (the best), as the runtime does, so both sides agree exactly.
    """
    results = []
    for image_predictions in predictions:
        boxes = xywh_to_xyxy(image_predictions[:4].T)
        class_scores = image_predictions[4:].T
        scores, class_ids = class_scores.max(1)
        mask = scores > conf_threshold
        boxes, scores, class_ids = boxes[mask], scores[mask], class_ids[mask]
        keep, kept_scores = batched_nms(boxes, scores, class_ids, iou_threshold, soft, sigma)
        keep, kept_scores = keep[:max_detections], kept_scores[:max_detections]
        results.append(torch.cat((boxes[keep], kept_scores[:, None], class_ids[keep, None].to(boxes.dtype)), 1))
    return results
