"""Pair metrics against torchmetrics (an independent implementation) and hand-made cases."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from torchmetrics.classification import BinaryAUROC, BinaryAveragePrecision, BinaryROC

from vloc_train.metrics.pairs import (
    auc_roc,
    average_precision,
    choose_threshold,
    confusion_matrix,
    evaluate_pairs,
    recall_at_full_precision,
    roc_curve,
)


def random_pairs(seed: int, n: int = 300, ties: bool = False) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 2, n)
    distances = rng.normal(1.0 - 0.6 * labels, 0.4)
    if ties:
        distances = np.round(distances, 1)
    return labels, distances


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("ties", [False, True])
def test_auc_and_ap_match_torchmetrics(seed: int, ties: bool) -> None:
    labels, distances = random_pairs(seed, ties=ties)
    # torchmetrics scores "higher = positive"; a small distance means same place.
    scores = torch.tensor(-distances)
    target = torch.tensor(labels)
    assert auc_roc(labels, distances) == pytest.approx(BinaryAUROC()(scores, target).item(), abs=1e-6)
    assert average_precision(labels, distances) == pytest.approx(BinaryAveragePrecision()(scores, target).item(), abs=1e-6)
    fpr, tpr, _ = roc_curve(labels, distances)
    reference_fpr, reference_tpr, _ = BinaryROC()(scores, target)
    np.testing.assert_allclose(fpr, reference_fpr.numpy(), atol=1e-6)
    np.testing.assert_allclose(tpr, reference_tpr.numpy(), atol=1e-6)


def test_hand_case() -> None:
    labels = np.array([1, 1, 0, 1, 0, 0])
    distances = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    # Ranking by distance: + + - + - -  -> 8 of 9 positive/negative pairs ordered correctly.
    assert auc_roc(labels, distances) == pytest.approx(8 / 9)
    # AP: precision at each positive = 1, 1, 3/4 -> mean 11/12.
    assert average_precision(labels, distances) == pytest.approx((1 + 1 + 0.75) / 3)
    assert recall_at_full_precision(labels, distances) == pytest.approx(2 / 3)
    threshold = choose_threshold(labels, distances)
    # Admitting two or four pairs both give 5/6 correct; the tie goes to the tighter threshold
    # (fewer false loop closures), halfway between 0.2 and 0.3.
    assert threshold == pytest.approx(0.25)
    matrix = confusion_matrix(labels, distances, threshold)
    assert matrix.tolist() == [[3, 0], [1, 2]]
    metrics = evaluate_pairs(labels, distances).metrics
    assert metrics["accuracy"] == pytest.approx(5 / 6)
    assert metrics["recall"] == pytest.approx(2 / 3)
    assert metrics["specificity"] == pytest.approx(1.0)
    assert metrics["precision"] == pytest.approx(1.0)
    assert metrics["f1"] == pytest.approx(0.8)
    assert choose_threshold(labels, distances, "f1") == pytest.approx(0.45)  # F1 6/7 admitting four


def test_given_threshold_is_used_unchanged() -> None:
    labels, distances = random_pairs(3)
    metrics = evaluate_pairs(labels, distances, threshold=0.5).metrics
    predicted = distances <= 0.5
    assert metrics["threshold"] == 0.5
    assert metrics["accuracy"] == pytest.approx(np.mean(predicted == labels.astype(bool)))
    assert metrics["recall"] == pytest.approx(predicted[labels == 1].mean())


def test_perfect_separation() -> None:
    labels = np.array([1, 1, 0, 0])
    distances = np.array([0.1, 0.2, 0.8, 0.9])
    metrics = evaluate_pairs(labels, distances).metrics
    assert metrics["auc_roc"] == 1.0 and metrics["auc_pr"] == 1.0 and metrics["recall_at_100p"] == 1.0
    assert metrics["accuracy"] == 1.0
    assert 0.2 < metrics["threshold"] < 0.8


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="0 .* or 1"):
        evaluate_pairs(np.array([0, 2]), np.array([0.1, 0.2]))
    with pytest.raises(ValueError, match="labels but"):
        evaluate_pairs(np.array([0, 1]), np.array([0.1]))


def write_scores(path, labels, distances) -> None:
    lines = ["image_a,image_b,label,distance"] + [f"a{i}.png,b{i}.png,{label},{d}" for i, (label, d) in enumerate(zip(labels, distances))]
    path.write_text("\n".join(lines) + "\n")


def test_vloc_metrics_pairs_cli(tmp_path) -> None:
    labels, distances = random_pairs(4, n=120)
    scores = tmp_path / "scores.csv"
    write_scores(scores, labels, distances)
    result = subprocess.run([sys.executable, "-m", "vloc_train.cli.metrics", "pairs", "--scores", str(scores), "--threshold", "0.6"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    output = json.loads(result.stdout)
    expected = evaluate_pairs(labels, distances, 0.6).metrics
    for key, value in expected.items():
        assert output[key] == pytest.approx(value)
    assert output["confusion_matrix"]["rows_true_cols_predicted"] == confusion_matrix(labels, distances, 0.6).tolist()


def test_vloc_metrics_pairs_cli_bad_row(tmp_path) -> None:
    scores = tmp_path / "scores.csv"
    scores.write_text("image_a,image_b,label,distance\na.png,b.png,1,0.2\na.png,c.png,1,far\n")
    result = subprocess.run([sys.executable, "-m", "vloc_train.cli.metrics", "pairs", "--scores", str(scores)], capture_output=True, text=True)
    assert result.returncode == 2
    assert "scores.csv:3" in result.stderr and "distance" in result.stderr
    assert "Traceback" not in result.stderr
    missing = subprocess.run([sys.executable, "-m", "vloc_train.cli.metrics", "pairs", "--scores", str(tmp_path / "nope.csv")], capture_output=True, text=True)
    assert missing.returncode == 2 and "not found" in missing.stderr


# ---------------------------------------------------------------- retrieval (vloc_train.metrics.retrieval)


def _brute_force_retrieval(distances: np.ndarray, positives: list[set[int]], ks=(1, 5, 10)) -> dict[str, float]:
    """Query by query and threshold by threshold, no vectorisation: the reference implementation."""
    answerable = [q for q, matches in enumerate(positives) if matches]
    result = {}
    for k in ks:
        hits = 0
        for q in answerable:
            ranked = sorted(range(distances.shape[1]), key=lambda r: (distances[q, r], r))
            hits += any(r in positives[q] for r in ranked[:k])
        result[f"recall_at_{k}"] = hits / len(answerable)
    best = [min(range(distances.shape[1]), key=lambda r: (distances[q, r], r)) for q in range(distances.shape[0])]
    best_distance = [distances[q, best[q]] for q in range(distances.shape[0])]
    points = []
    for threshold in sorted(set(best_distance)):
        accepted = [q for q in range(distances.shape[0]) if best_distance[q] <= threshold]
        correct = sum(best[q] in positives[q] for q in accepted)
        points.append((correct / len(accepted), correct / len(answerable)))
    area, previous_recall = 0.0, 0.0
    for precision, recall in points:
        area += (recall - previous_recall) * precision
        previous_recall = recall
    result["auc_pr"] = area
    result["recall_at_100p"] = max([recall for precision, recall in points if precision == 1.0], default=0.0)
    return result


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_retrieval_metrics_match_a_brute_force_reference(seed: int) -> None:
    from vloc_train.metrics.retrieval import retrieval_metrics

    rng = np.random.default_rng(seed)
    queries, references = 40, 25
    truth = rng.integers(0, references, queries)
    distances = np.round(rng.uniform(0.5, 2.0, (queries, references)), 1)  # rounded: ties on purpose
    distances[np.arange(queries), truth] -= rng.uniform(0.0, 1.0, queries)
    positives = [{int(t), int((t + 1) % references)} if q % 3 else {int(t)} for q, t in enumerate(truth)]
    positives[5] = set()  # a query with no true match: out of Recall@K, a false acceptance in the PR curve
    got = retrieval_metrics(distances, positives)
    expected = _brute_force_retrieval(distances, positives)
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, abs=1e-12), key
    assert got["queries"] == 40 and got["answerable_queries"] == 39


def test_retrieval_hand_made_case() -> None:
    from vloc_train.metrics.retrieval import retrieval_metrics

    distances = np.array([[0.1, 0.5, 0.9], [0.8, 0.2, 0.3], [0.4, 0.6, 0.35]])
    positives = [[0], [2], [1]]
    metrics = retrieval_metrics(distances, positives, ks=(1, 2, 3))
    # Query 0 right at rank 1; query 1 right at rank 2; query 2 right at rank 3.
    assert (metrics["recall_at_1"], metrics["recall_at_2"], metrics["recall_at_3"]) == pytest.approx((1 / 3, 2 / 3, 1.0))
    # Best distances 0.1 (right), 0.2 (wrong), 0.35 (wrong): P/R = (1, 1/3), (1/2, 1/3), (1/3, 1/3).
    assert metrics["auc_pr"] == pytest.approx(1 / 3) and metrics["recall_at_100p"] == pytest.approx(1 / 3)


def test_retrieval_refuses_inconsistent_ground_truth() -> None:
    from vloc_train.metrics.retrieval import retrieval_metrics

    with pytest.raises(ValueError, match="ground-truth rows"):
        retrieval_metrics(np.zeros((3, 2)), [[0], [1]])
    with pytest.raises(ValueError, match="out of range"):
        retrieval_metrics(np.zeros((2, 2)), [[0], [2]])
    with pytest.raises(ValueError, match="no query has a true match"):
        retrieval_metrics(np.zeros((2, 2)), [[], []])
