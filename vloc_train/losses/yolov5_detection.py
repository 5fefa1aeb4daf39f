"""YOLOv5's detection loss: box IoU loss (GIoU, as in seed 003, or CIoU), objectness, BCE classes.

Targets are matched to anchors by shape ratio: a ground-truth box goes to every anchor whose
width and height ratios to it stay below ``anchor_threshold`` (4.0), in its own grid cell and the
two nearest neighbouring cells (YOLOv5's 0.5 offset trick), on every level. The objectness target
of a matched prediction is its (detached, clamped) IoU with the box.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from vloc_train.losses.iou import paired_iou
from vloc_train.models.box_ops import xywh_to_xyxy

BOX_IOU_KINDS = ("giou", "ciou")
# Objectness balance per level (P3, P4, P5): small-object maps carry more weight.
LEVEL_BALANCE = (4.0, 1.0, 0.4)


class YoloV5DetectionLoss(nn.Module):
    """Loss of an anchor-based :class:`~vloc_train.models.yolov5.YoloV5Detect` head.

    ``forward(maps, targets, image_size)`` takes the head's raw training maps (N, A, H, W, 5 + nc)
    per level and targets (M, 6) = (image index, class, cx, cy, w, h) with box coordinates
    normalised to the image; returns (total, parts) where parts holds box / obj / cls.
    Gains follow YOLOv5's hyp.scratch: box 0.05, obj 1.0, cls 0.5, rescaled to the number of
    levels, classes and image size as YOLOv5 does; the total is multiplied by the batch size.
    """

    def __init__(self, num_classes: int, anchors: torch.Tensor, strides: tuple[int, ...], box_loss: str = "giou",
                 box_gain: float = 0.05, obj_gain: float = 1.0, cls_gain: float = 0.5, anchor_threshold: float = 4.0):
        super().__init__()
        if box_loss not in BOX_IOU_KINDS:
            raise ValueError(f"unknown box loss {box_loss!r}; choose from {', '.join(BOX_IOU_KINDS)}")
        self.num_classes = num_classes
        self.box_loss = box_loss
        self.strides = tuple(strides)
        self.num_levels = len(strides)
        self.register_buffer("anchors_pixels", anchors.detach().clone().float())  # (levels, anchors, 2)
        self.box_gain = box_gain * 3 / self.num_levels
        self.cls_gain = cls_gain * num_classes / 80 * 3 / self.num_levels
        self.obj_gain = obj_gain * 3 / self.num_levels
        self.anchor_threshold = anchor_threshold
        self.balance = LEVEL_BALANCE if self.num_levels == 3 else (4.0, 1.0, 0.25, 0.06, 0.02)[: self.num_levels]

    def forward(self, maps: list[torch.Tensor], targets: torch.Tensor, image_size: tuple[int, int]):
        device = maps[0].device
        box_loss = torch.zeros((), device=device)
        obj_loss = torch.zeros((), device=device)
        cls_loss = torch.zeros((), device=device)
        image_h, image_w = image_size
        for level, raw in enumerate(maps):
            batch, num_anchors, grid_h, grid_w, _ = raw.shape
            obj_target = torch.zeros(raw.shape[:4], device=device, dtype=raw.dtype)
            matches = self._match(targets, level, grid_h, grid_w, image_h, image_w, num_anchors)
            if matches is not None:
                image_index, anchor_index, cell_y, cell_x, box_target, class_target, anchor_wh = matches
                chosen = raw[image_index, anchor_index, cell_y, cell_x]
                xy = chosen[:, :2].sigmoid() * 2 - 0.5
                wh = (chosen[:, 2:4].sigmoid() * 2) ** 2 * anchor_wh
                predicted = torch.cat((xy, wh), dim=1)
                iou = paired_iou(xywh_to_xyxy(predicted), xywh_to_xyxy(box_target), self.box_loss)
                box_loss = box_loss + (1.0 - iou).mean()
                obj_target[image_index, anchor_index, cell_y, cell_x] = iou.detach().clamp(min=0).to(raw.dtype)
                if self.num_classes > 1:
                    one_hot = F.one_hot(class_target, self.num_classes).to(raw.dtype)
                    cls_loss = cls_loss + F.binary_cross_entropy_with_logits(chosen[:, 5:], one_hot)
            obj_loss = obj_loss + F.binary_cross_entropy_with_logits(raw[..., 4], obj_target) * self.balance[level]
        scale_obj = self.obj_gain * (image_h * image_w) / (640 * 640)
        box_loss, obj_loss, cls_loss = box_loss * self.box_gain, obj_loss * scale_obj, cls_loss * self.cls_gain
        batch_size = maps[0].shape[0]
        total = (box_loss + obj_loss + cls_loss) * batch_size
        return total, {"box": box_loss.detach(), "obj": obj_loss.detach(), "cls": cls_loss.detach()}

    def _match(self, targets: torch.Tensor, level: int, grid_h: int, grid_w: int, image_h: int, image_w: int,
               num_anchors: int):
        """Assignments of targets to (image, anchor, cell) on one level; None when nothing matches."""
        if targets.numel() == 0:
            return None
        device = targets.device
        stride = self.strides[level]
        anchor_wh = self.anchors_pixels[level].to(device) / stride  # in grid cells
        # box in grid units
        scale = torch.tensor([grid_w, grid_h, grid_w, grid_h], device=device, dtype=targets.dtype)
        boxes = targets[:, 2:6] * scale
        ratio = boxes[None, :, 2:4] / anchor_wh[:, None, :]  # (anchors, M, 2)
        shape_ok = torch.max(ratio, 1.0 / ratio).max(dim=2).values < self.anchor_threshold
        anchor_index, target_index = shape_ok.nonzero(as_tuple=True)
        if anchor_index.numel() == 0:
            return None
        centre = boxes[target_index, :2]
        inverse = torch.tensor([grid_w, grid_h], device=device, dtype=targets.dtype) - centre
        fraction, inverse_fraction = centre % 1.0, inverse % 1.0
        # the cell itself plus the neighbours the centre lies nearest to (left/up, right/down)
        use = torch.stack((
            torch.ones_like(centre[:, 0], dtype=torch.bool),
            (fraction[:, 0] < 0.5) & (centre[:, 0] > 1.0),
            (fraction[:, 1] < 0.5) & (centre[:, 1] > 1.0),
            (inverse_fraction[:, 0] < 0.5) & (inverse[:, 0] > 1.0),
            (inverse_fraction[:, 1] < 0.5) & (inverse[:, 1] > 1.0),
        ))
        offsets = torch.tensor([[0, 0], [1, 0], [0, 1], [-1, 0], [0, -1]], device=device, dtype=targets.dtype) * 0.5
        option, pair = use.nonzero(as_tuple=True)
        anchor_index, target_index = anchor_index[pair], target_index[pair]
        centre = centre[pair]
        cell = (centre - offsets[option]).long()
        cell_x = cell[:, 0].clamp(0, grid_w - 1)
        cell_y = cell[:, 1].clamp(0, grid_h - 1)
        box_target = torch.cat((centre - cell.to(centre.dtype), boxes[target_index, 2:4]), dim=1)
        return (
            targets[target_index, 0].long(), anchor_index, cell_y, cell_x, box_target,
            targets[target_index, 1].long(), anchor_wh[anchor_index],
        )


class AnchorDetectionLoss(nn.Module):
    """:class:`YoloV5DetectionLoss` with the detection family's loss interface (``DetectionModule``).

    ``forward(maps, targets)`` takes the raw maps of an
    :class:`~vloc_train.models.yolov5.AnchorDetectHead` and the (M, 6) normalised targets, takes the
    input size from the first map and its stride, and returns (total x batch, detached parts) with
    parts = box, obj, cls (``part_names``).
    """

    part_names = ("box_loss", "obj_loss", "cls_loss")

    def __init__(self, num_classes: int, anchors: torch.Tensor, strides: tuple[int, ...], box_loss: str = "ciou",
                 box_gain: float = 0.05, obj_gain: float = 1.0, cls_gain: float = 0.5, anchor_threshold: float = 4.0):
        super().__init__()
        self.strides = tuple(int(stride) for stride in strides)
        self.loss = YoloV5DetectionLoss(num_classes, anchors, self.strides, box_loss, box_gain, obj_gain, cls_gain, anchor_threshold)

    def forward(self, maps: list[torch.Tensor], targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        height, width = maps[0].shape[2:4]
        total, parts = self.loss(maps, targets, (int(height) * self.strides[0], int(width) * self.strides[0]))
        return total, torch.stack((parts["box"], parts["obj"], parts["cls"]))
