"""Place-recognition retrieval metrics: each query ranks every reference by distance (small = same place).

``positives[q]`` holds the indices of the references that show query q's place (a
ground-truth file, or a pairs CSV's label-1 pairs). Queries without any true match are
left out of Recall@K (they cannot be answered) but stay in the best-match decision, where
accepting any match for them is a false loop closure.

- ``recall_at_K``: share of answerable queries with a true match among their K nearest
  references (ties broken by reference order, as a stable sort).
- The best-match decision: each query's nearest reference is accepted as a loop closure
  when its distance is <= a threshold. Sweeping the threshold over every distinct best
  distance gives a PR curve with precision = correct accepted / accepted and recall =
  correct accepted / answerable queries; ``auc_pr`` is its step-sum area (as
  :func:`vloc_train.metrics.pairs.average_precision`) and ``recall_at_100p`` the largest
  recall reached without a single wrong acceptance.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

RETRIEVAL_KS = (1, 5, 10)
RETRIEVAL_KEYS = ("recall_at_1", "recall_at_5", "recall_at_10", "auc_pr", "recall_at_100p")


def _positive_mask(positives: Sequence[Iterable[int]], queries: int, references: int) -> np.ndarray:
    if len(positives) != queries:
        raise ValueError(f"{len(positives)} ground-truth rows for {queries} queries")
    mask = np.zeros((queries, references), dtype=bool)
    for query, matches in enumerate(positives):
        indices = np.asarray(list(matches), dtype=np.int64)
        if indices.size and (indices.min() < 0 or indices.max() >= references):
            raise ValueError(f"query {query}: reference index out of range 0..{references - 1}")
        mask[query, indices] = True
    return mask


@dataclass(frozen=True)
class BestMatches:
    """Each query's nearest reference, its distance, and whether it is a true match."""

    reference: np.ndarray  # (Q,) int
    distance: np.ndarray  # (Q,) float
    correct: np.ndarray  # (Q,) bool
    answerable: np.ndarray  # (Q,) bool: the query has at least one true match


def best_matches(distances: np.ndarray, positives: Sequence[Iterable[int]]) -> BestMatches:
    distances = np.asarray(distances, dtype=np.float64)
    if distances.ndim != 2 or 0 in distances.shape:
        raise ValueError(f"distances must be a non-empty (queries, references) matrix, got shape {distances.shape}")
    if not np.all(np.isfinite(distances)):
        raise ValueError("distances must be finite numbers")
    mask = _positive_mask(positives, *distances.shape)
    best = np.argmin(distances, axis=1)  # first minimum = stable order
    rows = np.arange(distances.shape[0])
    return BestMatches(best, distances[rows, best], mask[rows, best], mask.any(axis=1))


def recall_at_k(distances: np.ndarray, positives: Sequence[Iterable[int]], ks: Sequence[int] = RETRIEVAL_KS) -> dict[str, float]:
    distances = np.asarray(distances, dtype=np.float64)
    mask = _positive_mask(positives, *distances.shape)
    answerable = mask.any(axis=1)
    if not answerable.any():
        raise ValueError("no query has a true match; Recall@K is undefined")
    order = np.argsort(distances, axis=1, kind="stable")
    hits = np.take_along_axis(mask, order, axis=1)[answerable]
    # K larger than the reference count: every reference is retrieved.
    return {f"recall_at_{k}": float(hits[:, : min(k, hits.shape[1])].any(axis=1).mean()) for k in ks}


def best_match_pr_curve(matches: BestMatches) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(precision, recall, thresholds) of accepting best matches with distance <= threshold, loosest last."""
    answerable = int(matches.answerable.sum())
    if answerable == 0:
        raise ValueError("no query has a true match; the best-match PR curve is undefined")
    order = np.argsort(matches.distance, kind="mergesort")
    sorted_distance, sorted_correct = matches.distance[order], matches.correct[order]
    last_of_run = np.r_[np.nonzero(np.diff(sorted_distance))[0], sorted_distance.size - 1]
    true_positives = np.cumsum(sorted_correct)[last_of_run]
    accepted = last_of_run + 1
    return true_positives / accepted, true_positives / answerable, sorted_distance[last_of_run]


def retrieval_metrics(distances: np.ndarray, positives: Sequence[Iterable[int]], ks: Sequence[int] = RETRIEVAL_KS) -> dict[str, float]:
    """Recall@K plus the best-match decision's PR AUC and recall at 100 % precision."""
    positives = [list(matches) for matches in positives]
    metrics = recall_at_k(distances, positives, ks)
    matches = best_matches(distances, positives)
    precision, recall, _ = best_match_pr_curve(matches)
    metrics["auc_pr"] = float(np.sum(np.diff(np.r_[0.0, recall]) * precision))
    exact = precision >= 1.0
    metrics["recall_at_100p"] = float(recall[exact].max()) if exact.any() else 0.0
    metrics["queries"] = float(len(positives))
    metrics["answerable_queries"] = float(matches.answerable.sum())
    return metrics
