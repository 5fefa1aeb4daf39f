"""YOLOv8 loss: assigner behaviour, empty images, config-selected box loss, and that it trains."""

from __future__ import annotations

import torch

from vloc_train.losses.detection import DetectionLoss, TaskAlignedAssigner
from vloc_train.losses.iou import IoULoss, WiseIoULoss
from vloc_train.models.yolov8 import build_yolov8, make_anchors


def test_assigner_picks_topk_anchors_inside_the_box_with_its_class():
    anchor_points, strides = make_anchors([(8, 8)], [8], torch.device("cpu"), torch.float32)
    anchor_points = anchor_points * strides  # pixels, 64 x 64 image
    anchors = len(anchor_points)
    gt_boxes = torch.tensor([[[8.0, 8.0, 40.0, 40.0]]])
    pred_boxes = gt_boxes.expand(1, anchors, 4).clone()  # every prediction equals the gt
    pred_scores = torch.full((1, anchors, 3), 0.5)
    assigner = TaskAlignedAssigner(topk=10, num_classes=3)
    target_boxes, target_scores, foreground = assigner(pred_scores, pred_boxes, anchor_points, torch.tensor([[[2.0]]]), gt_boxes, torch.ones(1, 1, 1))
    inside = ((anchor_points > 8) & (anchor_points < 40)).all(1)
    assert foreground.sum() == 10  # 16 anchors inside, top 10 kept
    assert (inside[foreground[0]]).all()
    assert (target_scores[0, foreground[0]].argmax(1) == 2).all()
    assert torch.allclose(target_scores[0, foreground[0], 2], torch.ones(10))  # normalised to the best IoU (1)
    assert torch.allclose(target_boxes[0, foreground[0]], gt_boxes[0].expand(10, 4))


def test_anchor_claimed_twice_goes_to_the_larger_overlap():
    anchor_points = torch.tensor([[20.0, 20.0]])
    gt_boxes = torch.tensor([[[0.0, 0.0, 40.0, 40.0], [10.0, 10.0, 30.0, 30.0]]])
    pred_boxes = torch.tensor([[[11.0, 11.0, 29.0, 29.0]]])
    assigner = TaskAlignedAssigner(topk=10, num_classes=2)
    _, target_scores, foreground = assigner(torch.full((1, 1, 2), 0.5), pred_boxes, anchor_points, torch.tensor([[[0.0], [1.0]]]), gt_boxes, torch.ones(1, 2, 1))
    assert foreground.all() and target_scores[0, 0].argmax() == 1


def test_loss_with_no_targets_is_classification_only():
    model = build_yolov8(3, structure="trim")
    loss_fn = DetectionLoss(3, model.strides)
    total, parts = loss_fn(model(torch.rand(2, 3, 64, 64)), torch.zeros(0, 6))
    assert torch.isfinite(total) and parts[0] == 0 and parts[2] == 0 and parts[1] > 0


def test_box_loss_comes_from_config_and_wiou_mean_moves():
    assert isinstance(DetectionLoss(3, (8, 16, 32)).box_loss, IoULoss)
    loss_fn = DetectionLoss(3, (8, 16), box_loss="wiou_v3", wiou_momentum=0.5)
    assert isinstance(loss_fn.box_loss, WiseIoULoss)
    model = build_yolov8(3, structure="trim")
    targets = torch.tensor([[0, 1, 0.5, 0.5, 0.4, 0.4], [1, 0, 0.3, 0.3, 0.2, 0.3]])
    loss_fn(model(torch.rand(2, 3, 64, 64)), targets)
    assert loss_fn.box_loss.iou_mean.item() < 1.0


def test_loss_decreases_when_overfitting_one_batch():
    torch.manual_seed(0)
    model = build_yolov8(2, structure="trim")
    loss_fn = DetectionLoss(2, model.strides)
    images = torch.rand(2, 3, 64, 64)
    targets = torch.tensor([[0, 0, 0.5, 0.5, 0.5, 0.5], [1, 1, 0.25, 0.3, 0.3, 0.4]])
    optimiser = torch.optim.Adam(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(25):
        total, parts = loss_fn(model(images), targets)
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
        losses.append(total.item())
    assert losses[-1] < 0.6 * losses[0]
