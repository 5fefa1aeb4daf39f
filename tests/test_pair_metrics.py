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
