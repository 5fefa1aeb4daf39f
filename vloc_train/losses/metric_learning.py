"""Metric-learning losses over a batch of embeddings labelled by place, with in-batch mining.

A batch holds several views of each of several places (``labels`` = place ids). Every
loss here sees all pairs of the batch, so each image is compared against every other
place in it, not only the one partner a pairs CSV gives it:

- :func:`batch_hard_triplet_loss` (Hermans, Beyer and Leibe 2017, "In Defense of the Triplet
  Loss for Person Re-Identification"): for every anchor, its farthest positive and its
  nearest negative (:func:`hardest_pairs`), ``max(0, d_ap - d_an + margin)`` (or the soft
  margin ``log(1 + exp(d_ap - d_an))``), averaged over the anchors that have both.
- :func:`multi_similarity_loss` (Wang et al. 2019, "Multi-Similarity Loss with General Pair
  Weighting for Deep Metric Learning"), on cosine similarities with the paper's pair mining.
- :func:`batch_contrastive_loss`: the paper's contrastive loss (Hadsell et al. 2006) over
  every pair of the batch, positives and negatives averaged separately.

Distances follow :func:`vloc_train.models.siamese.pair_distance` (``euclidean``,
``l2_euclidean``, ``cosine``), so the loss optimises the distance the network is scored and
deployed with. :func:`labels_from_pairs` turns a pairs batch (image_a, image_b, label) into
the same form, so every loss also trains from pairs CSVs.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from vloc_train.losses.contrastive import contrastive_loss

DISTANCES = ("euclidean", "l2_euclidean", "cosine")


def pairwise_distances(embeddings: torch.Tensor, distance: str = "euclidean") -> torch.Tensor:
    """(N, N) distances between the rows of ``embeddings``, as ``pair_distance`` computes them per pair."""
    if distance not in DISTANCES:
        raise ValueError(f"unknown distance {distance!r}; choose from {', '.join(DISTANCES)}")
    if distance == "cosine":
        unit = nn.functional.normalize(embeddings, dim=1)
        return 1.0 - unit @ unit.T
    vectors = nn.functional.normalize(embeddings, dim=1) if distance == "l2_euclidean" else embeddings
    # Differences rather than the |a|^2 + |b|^2 - 2ab expansion: exact zeros on the diagonal and
    # no cancellation for nearby embeddings; the epsilon keeps sqrt's gradient finite there.
    squared = ((vectors[:, None, :] - vectors[None, :, :]) ** 2).sum(dim=2)
    return torch.sqrt(squared + 1e-12)


def _masks(labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(positive, negative) boolean (N, N) masks; positive excludes the diagonal."""
    labels = labels.reshape(-1)
    same = labels[:, None] == labels[None, :]
    eye = torch.eye(len(labels), dtype=torch.bool, device=labels.device)
    return same & ~eye, ~same


def hardest_pairs(distances: torch.Tensor, labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batch-hard mining: per anchor, the index of its farthest positive and of its nearest negative.

    Returns ``(positive_index, negative_index, valid)``; ``valid`` marks the anchors that have
    at least one positive and one negative in the batch (the indices of the others are
    meaningless). Ties go to the lowest index (``torch.max``/``torch.min`` semantics).
    """
    positive, negative = _masks(labels)
    inf = torch.tensor(float("inf"), dtype=distances.dtype, device=distances.device)
    farthest_positive = torch.where(positive, distances, -inf).argmax(dim=1)
    nearest_negative = torch.where(negative, distances, inf).argmin(dim=1)
    valid = positive.any(dim=1) & negative.any(dim=1)
    return farthest_positive, nearest_negative, valid


def batch_hard_triplet_loss(
    embeddings: torch.Tensor,
    labels: torch.Tensor,
    margin: float = 0.2,
    distance: str = "euclidean",
    soft: bool = False,
) -> torch.Tensor:
    """Batch-hard triplet loss: mean over valid anchors of ``[d(a, hardest p) - d(a, hardest n) + margin]_+``.

    ``soft``: the soft margin ``log(1 + exp(d_ap - d_an))`` instead (no margin to choose).
    An anchor without a positive or a negative in the batch contributes nothing; a batch
    without any valid anchor gives 0 (connected to the graph, so backward still works).
    """
    if not soft and margin < 0:
        raise ValueError(f"triplet margin must be >= 0, got {margin}")
    distances = pairwise_distances(embeddings, distance)
    positive_index, negative_index, valid = hardest_pairs(distances.detach(), labels)
    if not valid.any():
        return embeddings.sum() * 0.0
    rows = torch.arange(len(distances), device=distances.device)[valid]
    gap = distances[rows, positive_index[valid]] - distances[rows, negative_index[valid]]
    per_anchor = nn.functional.softplus(gap) if soft else torch.clamp(gap + margin, min=0.0)
    return per_anchor.mean()


def multi_similarity_loss(
    embeddings: torch.Tensor,
    labels: torch.Tensor,
    alpha: float = 2.0,
    beta: float = 50.0,
    base: float = 0.5,
    epsilon: float = 0.1,
) -> torch.Tensor:
    """Multi-similarity loss (Wang et al. 2019) on cosine similarities S of the embeddings.

    Mining (the paper's): a negative pair is kept when ``S_an + epsilon > min_p S_ap`` and a
    positive pair when ``S_ap - epsilon < max_n S_an``. Per anchor with kept pairs:

        1/alpha * log(1 + sum_p exp(-alpha (S_ap - base))) + 1/beta * log(1 + sum_n exp(beta (S_an - base)))

    averaged over the batch (anchors with nothing kept count as 0, as in the reference code's
    division by the batch size).
    """
    if alpha <= 0 or beta <= 0:
        raise ValueError(f"multi-similarity alpha and beta must be positive, got {alpha}, {beta}")
    unit = nn.functional.normalize(embeddings, dim=1)
    similarity = unit @ unit.T
    positive, negative = _masks(labels)
    inf = torch.tensor(float("inf"), dtype=similarity.dtype, device=similarity.device)
    detached = similarity.detach()
    hardest_positive = torch.where(positive, detached, inf).amin(dim=1, keepdim=True)
    hardest_negative = torch.where(negative, detached, -inf).amax(dim=1, keepdim=True)
    kept_negative = negative & (detached + epsilon > hardest_positive)
    kept_positive = positive & (detached - epsilon < hardest_negative)
    # Anchors need both kinds kept (the reference implementation skips the others).
    usable = kept_positive.any(dim=1) & kept_negative.any(dim=1)
    zero = similarity.new_zeros(())
    positive_term = torch.log1p((torch.exp(-alpha * (similarity - base)) * kept_positive).sum(dim=1)) / alpha
    negative_term = torch.log1p((torch.exp(beta * (similarity - base)) * kept_negative).sum(dim=1)) / beta
    per_anchor = torch.where(usable, positive_term + negative_term, zero)
    return per_anchor.sum() / len(labels)


def batch_contrastive_loss(
    embeddings: torch.Tensor, labels: torch.Tensor, margin: float = 5.0, distance: str = "euclidean"
) -> torch.Tensor:
    """The paper's contrastive loss over every pair i < j of the batch: mean over the positive
    pairs plus mean over the negative pairs, halved (a batch of P places has far more negative
    pairs than positive ones; without the balance the positives' pull would vanish)."""
    distances = pairwise_distances(embeddings, distance)
    positive, negative = _masks(labels)
    upper = torch.triu(torch.ones_like(positive), diagonal=1)
    terms = []
    for mask, same in ((positive & upper, 1.0), (negative & upper, 0.0)):
        if mask.any():
            chosen = distances[mask]
            terms.append(contrastive_loss(chosen, torch.full_like(chosen, same), margin))
    if not terms:
        return embeddings.sum() * 0.0
    return sum(terms) / len(terms)


def labels_from_pairs(same_place: torch.Tensor) -> torch.Tensor:
    """Place labels for ``cat([images_a, images_b])`` of a pairs batch.

    Image a of pair i is place i; image b is the same place when the pair is positive and a
    place of its own (N + i) otherwise. The images of different pairs count as different
    places: in-batch mining then uses them as extra negatives.
    """
    count = same_place.shape[0]
    index = torch.arange(count, device=same_place.device)
    return torch.cat([index, torch.where(same_place > 0.5, index, index + count)])


# --------------------------------------------------------------------------- selection by config
LOSSES = ("contrastive", "batch_hard_triplet", "multi_similarity")


class PlaceLoss(nn.Module):
    """One of :data:`LOSSES` with its options, called on (embeddings, place labels).

    ``contrastive`` is the paper's loss (its margin is the Siamese module's ``margin`` unless
    the options give one); on a pairs batch the module keeps computing it on the pairs
    themselves, exactly as the paper does.
    """

    def __init__(self, name: str = "contrastive", distance: str = "euclidean", **options: Any):
        super().__init__()
        if name not in LOSSES:
            raise ValueError(f"unknown loss {name!r}; choose from {', '.join(LOSSES)}")
        allowed = {
            "contrastive": {"margin"},
            "batch_hard_triplet": {"margin", "soft"},
            "multi_similarity": {"alpha", "beta", "base", "epsilon"},
        }[name]
        unknown = sorted(set(options) - allowed)
        if unknown:
            raise ValueError(f"loss {name!r} has no option(s) {', '.join(unknown)}; it takes {', '.join(sorted(allowed))}")
        if distance not in DISTANCES:
            raise ValueError(f"unknown distance {distance!r}; choose from {', '.join(DISTANCES)}")
        self.name, self.distance, self.options = name, distance, dict(options)

    def forward(self, embeddings: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        if self.name == "batch_hard_triplet":
            return batch_hard_triplet_loss(embeddings, labels, distance=self.distance, **self.options)
        if self.name == "multi_similarity":
            return multi_similarity_loss(embeddings, labels, **self.options)
        return batch_contrastive_loss(embeddings, labels, distance=self.distance, **self.options)

    def extra_repr(self) -> str:
        return f"name={self.name}, distance={self.distance}, options={self.options}"


def loss_spec(spec: str | Mapping[str, Any] | None) -> tuple[str, dict[str, Any]]:
    """(name, options) from ``"batch_hard_triplet"`` or ``{"name": "batch_hard_triplet", "margin": 0.2}``."""
    if spec is None:
        return "contrastive", {}
    if isinstance(spec, str):
        return spec, {}
    if isinstance(spec, Mapping):
        options = {str(key): value for key, value in spec.items()}
        if "name" not in options:
            raise ValueError(f"a loss given as a mapping needs a 'name' ({', '.join(LOSSES)}); got keys {sorted(options)}")
        return str(options.pop("name")), options
    raise ValueError(f"loss must be a name or a mapping with 'name', got {type(spec).__name__}")
