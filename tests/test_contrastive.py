"""Contrastive loss (Hadsell et al. 2006) against the formula of REFERENCE.md, both label conventions."""

from __future__ import annotations

import pytest
import torch

from vloc_train.losses.contrastive import ContrastiveLoss, contrastive_loss


def hadsell(distance: float, paper_y: int, margin: float) -> float:
    """The formula verbatim: Y = 0 similar, Y = 1 dissimilar."""
    return (1 - paper_y) * 0.5 * distance**2 + paper_y * 0.5 * max(0.0, margin - distance) ** 2


@pytest.mark.parametrize("distance", [0.0, 0.3, 1.0, 1.7, 2.5])
@pytest.mark.parametrize("margin", [1.0, 2.0])
def test_same_place_label_one_is_paper_y_zero(distance: float, margin: float) -> None:
    d = torch.tensor([distance], dtype=torch.float64)
    same = contrastive_loss(d, torch.tensor([1]), margin, "none").item()
    different = contrastive_loss(d, torch.tensor([0]), margin, "none").item()
    assert same == pytest.approx(hadsell(distance, 0, margin))
    assert different == pytest.approx(hadsell(distance, 1, margin))


def test_values_by_hand() -> None:
    distance = torch.tensor([0.5, 0.5, 3.0, 3.0])
    labels = torch.tensor([1.0, 0.0, 1.0, 0.0])
    per_pair = contrastive_loss(distance, labels, margin=2.0, reduction="none")
    # same 0.5: 0.125; different 0.5 inside margin 2: 0.5 * 1.5^2 = 1.125; same 3: 4.5; different 3 beyond margin: 0.
    assert per_pair.tolist() == pytest.approx([0.125, 1.125, 4.5, 0.0])
    assert contrastive_loss(distance, labels, 2.0).item() == pytest.approx((0.125 + 1.125 + 4.5) / 4)
    assert ContrastiveLoss(2.0, "sum")(distance, labels).item() == pytest.approx(0.125 + 1.125 + 4.5)


def test_gradients_pull_same_and_push_different() -> None:
    distance = torch.tensor([0.8, 0.8], requires_grad=True)
    contrastive_loss(distance, torch.tensor([1, 0]), margin=1.0, reduction="sum").backward()
    assert distance.grad[0] > 0  # descending shrinks the same-place distance
    assert distance.grad[1] < 0  # and grows the different-place one


def test_bad_margin_and_reduction() -> None:
    with pytest.raises(ValueError, match="margin"):
        contrastive_loss(torch.ones(1), torch.ones(1), margin=0.0)
    with pytest.raises(ValueError, match="reduction"):
        contrastive_loss(torch.ones(1), torch.ones(1), reduction="max")
