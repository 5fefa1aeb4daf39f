"""``vloc-metrics pairs``: score any CSV of pair distances (from vloc or any other system).

The CSV needs columns ``image_a,image_b,label,distance`` (label 1 = same place; a small
distance means similar). Without ``--threshold`` the threshold that maximises accuracy on
this very file is used and reported: that is optimistic, so pass the threshold chosen on a
validation set when scoring a test set.

Example::

    vloc-metrics pairs --scores outputs/siamese/quickstart/<run>/test_scores.csv --threshold 0.42
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import numpy as np
from vloc_runtime.formats import FormatError

from vloc_train.metrics.pairs import THRESHOLD_CRITERIA, evaluate_pairs

REQUIRED_COLUMNS = ("image_a", "image_b", "label", "distance")


def read_scores_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(labels, distances) from a scores CSV; FormatError names the file, line and field on bad input."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "scores file not found")
    labels: list[int] = []
    distances: list[float] = []
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        missing = [column for column in REQUIRED_COLUMNS if column not in (reader.fieldnames or [])]
        if missing:
            raise FormatError(path, f"missing column(s) {', '.join(missing)}; expected header {','.join(REQUIRED_COLUMNS)}", 1)
        for row in reader:
            line = reader.line_num
            label_text = (row["label"] or "").strip()
            if label_text not in ("0", "1"):
                raise FormatError(path, f"label must be 0 or 1 (1 = same place), got {label_text!r}", line)
            try:
                distance = float(row["distance"])
            except (TypeError, ValueError):
                raise FormatError(path, f"distance must be a number, got {row['distance']!r}", line) from None
            if not math.isfinite(distance):
                raise FormatError(path, f"distance must be finite, got {row['distance']!r}", line)
            labels.append(int(label_text))
            distances.append(distance)
    if not labels:
        raise FormatError(path, "no pairs in the file")
    return np.asarray(labels), np.asarray(distances)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument("--scores", required=True, type=Path, help="CSV with image_a,image_b,label,distance")
    parser.add_argument("--threshold", type=float, default=None, help="distance at or below which a pair is called 'same place' (default: best accuracy on this file)")
    parser.add_argument("--criterion", choices=THRESHOLD_CRITERIA, default="accuracy", help="what the automatic threshold maximises")


def run(args: argparse.Namespace) -> dict:
    labels, distances = read_scores_csv(args.scores)
    if labels.sum() == 0 or labels.sum() == labels.size:
        raise FormatError(args.scores, "needs both same-place (label 1) and different-place (label 0) pairs")
    evaluation = evaluate_pairs(labels, distances, args.threshold, args.criterion)
    result: dict = dict(evaluation.metrics)
    result["threshold_source"] = "given" if args.threshold is not None else f"best {args.criterion} on this file"
    result["confusion_matrix"] = {"labels": ["different", "same"], "rows_true_cols_predicted": evaluation.confusion.tolist()}
    result["pairs"] = int(labels.size)
    result["positives"] = int(labels.sum())
    return result
