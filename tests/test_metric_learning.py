"""Metric-learning losses and in-batch mining against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from vloc_train.losses.metric_learning import (
    PlaceLoss,
    batch_contrastive_loss,
    batch_hard_triplet_loss,
    hardest_pairs,
    labels_from_pairs,
    loss_spec,
    multi_similarity_loss,
    pairwise_distances,
)
from vloc_train.models.siamese import pair_distance

# 1-D points: place 0 at 0, 1, 5; place 1 at 2, 9; place 2 (a single view, no positive) at 100.
POINTS = torch.tensor([[0.0], [1.0], [5.0], [2.0], [9.0], [100.0]], dtype=torch.float64)
LABELS = torch.tensor([0, 0, 0, 1, 1, 2])


def test_mining_picks_the_farthest_positive_and_the_nearest_negative() -> None:
    distances = pairwise_distances(POINTS)
    positive, negative, valid = hardest_pairs(distances, LABELS)
    # anchor 0 (at 0): positives at 1, 5 -> 5 (index 2); negatives 2, 9, 100 -> 2 (index 3)
    # anchor 1 (at 1): positives 0, 5 -> index 2; negatives -> 2 (index 3)
    # anchor 2 (at 5): positives 0, 1 -> 0 (index 0); negatives 2 (d 3), 9 (d 4) -> index 3
    # anchor 3 (at 2): positive 9 (index 4); negatives 0 (d 2), 1 (d 1), 5 (d 3) -> index 1
    # anchor 4 (at 9): positive 2 (index 3); negatives 0, 1, 5 (d 4), 100 -> index 2
    assert positive[:5].tolist() == [2, 2, 0, 4, 3]
    assert negative[:5].tolist() == [3, 3, 3, 1, 2]
    assert valid.tolist() == [True, True, True, True, True, False]  # the single view has no positive


def test_batch_hard_triplet_by_hand() -> None:
    # d_ap - d_an + 1 per valid anchor: 5-2+1, 4-1+1, 5-3+1, 7-1+1, 7-4+1 = 4, 4, 3, 7, 4.
    loss = batch_hard_triplet_loss(POINTS, LABELS, margin=1.0)
    assert loss.item() == pytest.approx(22 / 5, abs=1e-9)
    soft = batch_hard_triplet_loss(POINTS, LABELS, soft=True)
    expected = sum(math.log1p(math.exp(gap)) for gap in (3, 3, 2, 6, 3)) / 5
    assert soft.item() == pytest.approx(expected, abs=1e-9)


def test_batch_hard_triplet_is_zero_beyond_the_margin_and_moves_only_mined_pairs() -> None:
    points = torch.tensor([[0.0], [0.1], [10.0], [10.2]], dtype=torch.float64, requires_grad=True)
    labels = torch.tensor([0, 0, 1, 1])
    assert batch_hard_triplet_loss(points, labels, margin=1.0).item() == 0.0
    # Places 0 and 1 overlap the margin; place 2 (at 100) is nobody's hardest negative and
    # satisfies the margin itself: it gets no gradient at all.
    close = torch.tensor([[0.0], [0.2], [0.5], [0.6], [100.0], [100.1]], dtype=torch.float64, requires_grad=True)
    batch_hard_triplet_loss(close, torch.tensor([0, 0, 1, 1, 2, 2]), margin=1.0).backward()
    assert close.grad[4:].abs().max().item() == 0.0
    # 0.5 is the hardest negative of anchors 0 and 1 and pulls towards 0.6: descent moves it right,
    # away from place 0 (d loss / d x = (-1 - 1 - 2 - 1) / 6).
    assert close.grad[2, 0].item() == pytest.approx(-5 / 6)


def test_multi_similarity_tiny_example() -> None:
    # Unit vectors at 0, 60 and 90 degrees; the first two are one place. Similarities:
    # S01 = 0.5, S02 = 0, S12 = cos 30 = 0.8660.
    angles = torch.tensor([0.0, math.pi / 3, math.pi / 2], dtype=torch.float64)
    embeddings = torch.stack([angles.cos(), angles.sin()], dim=1)
    labels = torch.tensor([0, 0, 1])
    # Anchor 0: its negative (S 0) is not within epsilon of its hardest positive (0.5): no pair
    # survives the mining, 0. Anchor 2 has no positive, 0. Anchor 1 keeps both pairs:
    # 1/2 log(1 + e^{-2 (0.5 - 0.5)}) + 1/50 log(1 + e^{50 (0.866 - 0.5)}).
    anchor_1 = 0.5 * math.log(2.0) + math.log1p(math.exp(50 * (math.sqrt(3) / 2 - 0.5))) / 50
    loss = multi_similarity_loss(embeddings, labels, alpha=2.0, beta=50.0, base=0.5, epsilon=0.1)
    assert loss.item() == pytest.approx(anchor_1 / 3, abs=1e-9)
    assert loss.item() == pytest.approx(0.237533, abs=1e-6)


def test_pairwise_distances_match_the_networks_pair_distance() -> None:
    embeddings = torch.rand(5, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    for distance in ("euclidean", "l2_euclidean", "cosine"):
        matrix = pairwise_distances(embeddings, distance)
        rows, columns = torch.triu_indices(5, 5, offset=1)
        expected = pair_distance(embeddings[rows], embeddings[columns], distance)
        torch.testing.assert_close(matrix[rows, columns], expected)
    with pytest.raises(ValueError, match="unknown distance"):
        pairwise_distances(embeddings, "manhattan")


def test_batch_contrastive_balances_positive_and_negative_pairs() -> None:
    points = torch.tensor([[0.0], [1.0], [3.0]], dtype=torch.float64)
    labels = torch.tensor([0, 0, 1])
    # positive pair (0,1) d=1: 0.5; negative pairs d=3, d=2 with margin 4: 0.5*1, 0.5*4 -> mean 1.25.
    assert batch_contrastive_loss(points, labels, margin=4.0).item() == pytest.approx((0.5 + 1.25) / 2)


def test_labels_from_pairs() -> None:
    # a-images are places 0..2; b of a positive pair shares its a's place, b of a negative is N + i.
    assert labels_from_pairs(torch.tensor([1.0, 0.0, 1.0])).tolist() == [0, 1, 2, 0, 4, 2]


def test_place_loss_selection_and_errors() -> None:
    assert loss_spec("batch_hard_triplet") == ("batch_hard_triplet", {})
    assert loss_spec({"name": "multi_similarity", "beta": 40}) == ("multi_similarity", {"beta": 40})
    loss = PlaceLoss("batch_hard_triplet", "euclidean", margin=1.0)
    assert loss(POINTS, LABELS).item() == pytest.approx(4.4)
    with pytest.raises(ValueError, match="unknown loss"):
        PlaceLoss("arcface")
    with pytest.raises(ValueError, match="no option"):
        PlaceLoss("multi_similarity", margin=0.2)
    with pytest.raises(ValueError, match="needs a 'name'"):
        loss_spec({"margin": 0.2})
