"""IoU-family losses against REFERENCE.md's Wise-IoU vectors and torchvision.ops."""

from __future__ import annotations

import pytest
import torch
import torchvision

from vloc_train.losses.iou import WiseIoULoss, build_box_loss, paired_iou, wiou_momentum

PRED = torch.tensor([[0.0, 0.0, 2.0, 2.0]], dtype=torch.float64)
TARGET = torch.tensor([[1.0, 1.0, 3.0, 3.0]], dtype=torch.float64)


def random_boxes(count: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    xy = torch.rand(count, 2, generator=generator, dtype=torch.float64) * 10
    wh = torch.rand(count, 2, generator=generator, dtype=torch.float64) * 5 + 0.1
    return torch.cat((xy, xy + wh), 1)


@pytest.mark.parametrize(
    "version, alpha, delta, mean, expected",
    [(1, 1.9, 3.0, 1.0, 0.9578734636), (2, 1.9, 3.0, 0.5, 1.2541507483), (3, 1.9, 3.0, 0.5, 1.2493025064), (3, 1.7, 2.7, 0.5, 1.0260875225)],
)
def test_wiou_reference_vectors(version, alpha, delta, mean, expected):
    loss = WiseIoULoss(version, alpha, delta, eps=0.0).eval()
    loss.iou_mean.fill_(mean)
    assert loss(PRED, TARGET).item() == pytest.approx(expected, abs=1e-7)


def test_wiou_v3_gain_is_one_at_delta_and_reference_at_beta_one():
    loss = WiseIoULoss(3, 1.9, 3.0)
    loss.iou_mean.fill_(0.5)
    assert loss.focusing(torch.tensor([1.5])).item() == pytest.approx(1.0, abs=1e-6)  # beta = 3
    assert loss.focusing(torch.tensor([0.5])).item() == pytest.approx(1.203333, abs=1e-6)  # beta = 1


def test_wiou_running_mean_updates_only_in_training_and_before_the_loss():
    loss = WiseIoULoss(3, 1.9, 3.0, momentum=0.1)
    value = loss(PRED, TARGET)  # training mode by default
    expected_mean = 0.9 * 1.0 + 0.1 * (6 / 7)
    assert loss.iou_mean.item() == pytest.approx(expected_mean, abs=1e-6)
    reference = WiseIoULoss(3, 1.9, 3.0).eval()
    reference.iou_mean.fill_(expected_mean)
    assert value.item() == pytest.approx(reference(PRED, TARGET).item(), abs=1e-6)
    loss.eval()
    loss(PRED, TARGET)
    assert loss.iou_mean.item() == pytest.approx(expected_mean, abs=1e-6)


def test_wiou_momentum_matches_paper_example():
    # 9.899e-05 in REFERENCE.md corresponds to n * t = 30,262 steps
    assert wiou_momentum(30_262, 1) == pytest.approx(9.899e-05, rel=1e-3)


@pytest.mark.parametrize(
    "kind, reference",
    [("giou", torchvision.ops.generalized_box_iou_loss), ("diou", torchvision.ops.distance_box_iou_loss), ("ciou", torchvision.ops.complete_box_iou_loss)],
)
def test_iou_losses_match_torchvision(kind, reference):
    pred, target = random_boxes(200, 1), random_boxes(200, 2)
    ours = build_box_loss(kind)(pred, target)
    theirs = reference(pred, target, reduction="none", eps=1e-7)
    assert torch.allclose(ours, theirs, atol=1e-5)


def test_plain_iou_matches_torchvision_diagonal():
    pred, target = random_boxes(50, 3), random_boxes(50, 4)
    assert torch.allclose(paired_iou(pred, target, "iou"), torchvision.ops.box_iou(pred, target).diagonal(), atol=1e-6)


def test_losses_are_differentiable():
    pred = random_boxes(10, 5).requires_grad_(True)
    for name in ("ciou", "giou", "wiou_v1", "wiou_v2", "wiou_v3"):
        build_box_loss(name)(pred, random_boxes(10, 6)).sum().backward()
        assert torch.isfinite(pred.grad).all()
        pred.grad = None


def test_unknown_loss_is_refused():
    with pytest.raises(ValueError, match="choose from"):
        build_box_loss("eiou")
