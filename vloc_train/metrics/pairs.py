"""Place-recognition pair metrics over distances (small distance = same place).

Labels follow vloc's pair files: 1 = same place (positive), 0 = different places. A pair
is predicted "same place" when its distance is <= the threshold. Curves are swept over
every distinct distance, so ties are handled as one step, like torchmetrics and sklearn.

Keys returned by :func:`pair_metrics` are DESIGN.md's: accuracy recall specificity
precision f1 auc_roc auc_pr recall_at_100p threshold (plus the confusion matrix).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

METRIC_KEYS = ("accuracy", "recall", "specificity", "precision", "f1", "auc_roc", "auc_pr", "recall_at_100p", "threshold")
THRESHOLD_CRITERIA = ("accuracy", "f1", "youden")


def _check(labels: np.ndarray, distances: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    labels = np.asarray(labels).astype(np.int64).ravel()
    distances = np.asarray(distances, dtype=np.float64).ravel()
    if labels.shape != distances.shape:
        raise ValueError(f"{labels.size} labels but {distances.size} distances")
    if labels.size == 0:
        raise ValueError("no pairs to score")
    if not np.all((labels == 0) | (labels == 1)):
        raise ValueError("labels must be 0 (different places) or 1 (same place)")
    if not np.all(np.isfinite(distances)):
        raise ValueError("distances must be finite numbers")
    return labels, distances


@dataclass(frozen=True)
class ThresholdSweep:
    """Cumulative counts when predicting positive for distance <= thresholds[k] (ascending, distinct)."""

    thresholds: np.ndarray
    true_positives: np.ndarray
    false_positives: np.ndarray
    positives: int
    negatives: int


def sweep(labels: np.ndarray, distances: np.ndarray) -> ThresholdSweep:
    labels, distances = _check(labels, distances)
    order = np.argsort(distances, kind="mergesort")
    sorted_distances, sorted_labels = distances[order], labels[order]
    # The last index of each run of equal distances: a threshold admits the whole run at once.
    last_of_run = np.r_[np.nonzero(np.diff(sorted_distances))[0], sorted_distances.size - 1]
    true_positives = np.cumsum(sorted_labels)[last_of_run]
    false_positives = (last_of_run + 1) - true_positives
    return ThresholdSweep(sorted_distances[last_of_run], true_positives, false_positives, int(labels.sum()), int((1 - labels).sum()))


def roc_curve(labels: np.ndarray, distances: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(false-positive rate, true-positive rate, thresholds), starting at (0, 0) with threshold -inf."""
    s = sweep(labels, distances)
    if s.positives == 0 or s.negatives == 0:
        raise ValueError("ROC needs both same-place and different-place pairs")
    fpr = np.r_[0.0, s.false_positives / s.negatives]
    tpr = np.r_[0.0, s.true_positives / s.positives]
    return fpr, tpr, np.r_[-np.inf, s.thresholds]


def auc_roc(labels: np.ndarray, distances: np.ndarray) -> float:
    fpr, tpr, _ = roc_curve(labels, distances)
    return float(np.trapezoid(tpr, fpr))


def pr_curve(labels: np.ndarray, distances: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(precision, recall, thresholds) at each distinct threshold, loosest last."""
    s = sweep(labels, distances)
    if s.positives == 0:
        raise ValueError("a PR curve needs at least one same-place pair")
    precision = s.true_positives / (s.true_positives + s.false_positives)
    recall = s.true_positives / s.positives
    return precision, recall, s.thresholds


def average_precision(labels: np.ndarray, distances: np.ndarray) -> float:
    """Area under the PR curve as the step sum  sum_k (R_k - R_{k-1}) P_k  (no interpolation)."""
    precision, recall, _ = pr_curve(labels, distances)
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def recall_at_full_precision(labels: np.ndarray, distances: np.ndarray) -> float:
    """The largest recall reachable without a single false loop closure (0 if none)."""
    precision, recall, _ = pr_curve(labels, distances)
    exact = precision >= 1.0
    return float(recall[exact].max()) if exact.any() else 0.0


def choose_threshold(labels: np.ndarray, distances: np.ndarray, criterion: str = "accuracy") -> float:
    """The distance threshold that maximises ``criterion`` on these pairs.

    The threshold sits halfway between the admitted distance and the next larger one, so
    it does not sit exactly on a training-set value. Ties go to the tighter threshold:
    a false loop closure corrupts a pose graph, a missed one only delays a correction.
    """
    if criterion not in THRESHOLD_CRITERIA:
        raise ValueError(f"unknown threshold criterion {criterion!r}; choose from {', '.join(THRESHOLD_CRITERIA)}")
    s = sweep(labels, distances)
    tp = np.r_[0, s.true_positives].astype(np.float64)
    fp = np.r_[0, s.false_positives].astype(np.float64)
    fn = s.positives - tp
    tn = s.negatives - fp
    if criterion == "accuracy":
        score = (tp + tn) / (s.positives + s.negatives)
    elif criterion == "f1":
        score = np.divide(2 * tp, 2 * tp + fp + fn, out=np.zeros_like(tp), where=(2 * tp + fp + fn) > 0)
    else:
        tpr = tp / max(s.positives, 1)
        tnr = tn / max(s.negatives, 1)
        score = tpr + tnr - 1.0
    best = int(np.argmax(score))  # index 0 = admit nothing
    candidates = np.r_[s.thresholds[0] - 1.0, s.thresholds, s.thresholds[-1] + 1.0]
    # candidates[best] is the last admitted distance (or below all); midpoint to the next one.
    return float(0.5 * (candidates[best] + candidates[best + 1])) if best > 0 else float(s.thresholds[0] - 0.5 * max(abs(s.thresholds[0]), 1e-6))


def confusion_matrix(labels: np.ndarray, distances: np.ndarray, threshold: float) -> np.ndarray:
    """[[TN, FP], [FN, TP]]: rows are the truth (0 different, 1 same), columns the prediction."""
    labels, distances = _check(labels, distances)
    predicted = (distances <= threshold).astype(np.int64)
    matrix = np.zeros((2, 2), dtype=np.int64)
    np.add.at(matrix, (labels, predicted), 1)
    return matrix


def _ratio(numerator: float, denominator: float) -> float:
    return float(numerator / denominator) if denominator > 0 else 0.0


def threshold_metrics(matrix: np.ndarray) -> dict[str, float]:
    (tn, fp), (fn, tp) = matrix.tolist()
    precision = _ratio(tp, tp + fp)
    recall = _ratio(tp, tp + fn)
    return {
        "accuracy": _ratio(tp + tn, tp + tn + fp + fn),
        "recall": recall,
        "specificity": _ratio(tn, tn + fp),
        "precision": precision,
        "f1": _ratio(2 * precision * recall, precision + recall),
    }


@dataclass(frozen=True)
class PairEvaluation:
    metrics: dict[str, float]
    confusion: np.ndarray


def evaluate_pairs(labels: np.ndarray, distances: np.ndarray, threshold: float | None = None, criterion: str = "accuracy") -> PairEvaluation:
    """Every pair metric; ``threshold=None`` chooses it on these pairs (do that on validation only)."""
    labels, distances = _check(labels, distances)
    if threshold is None:
        threshold = choose_threshold(labels, distances, criterion)
    matrix = confusion_matrix(labels, distances, threshold)
    metrics = threshold_metrics(matrix)
    both_classes = 0 < labels.sum() < labels.size
    metrics["auc_roc"] = auc_roc(labels, distances) if both_classes else float("nan")
    metrics["auc_pr"] = average_precision(labels, distances) if labels.sum() > 0 else float("nan")
    metrics["recall_at_100p"] = recall_at_full_precision(labels, distances) if labels.sum() > 0 else float("nan")
    metrics["threshold"] = float(threshold)
    return PairEvaluation({key: metrics[key] for key in METRIC_KEYS}, matrix)


def pair_metrics(labels: np.ndarray, distances: np.ndarray, threshold: float | None = None, criterion: str = "accuracy") -> dict[str, float]:
    """DESIGN.md's pair keys as plain floats."""
    return evaluate_pairs(labels, distances, threshold, criterion).metrics
