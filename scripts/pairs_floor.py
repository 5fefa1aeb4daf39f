#!/usr/bin/env python
"""The classical floor of a pairs CSV: raw pixels, HOG and ORB + RANSAC, scored as ``vloc-eval`` scores them.

No checkpoint needed: the same baselines (``vloc_train.eval.baselines``, same default sizes
as ``vloc-eval``'s ``files.*``) and the same pair metrics at the best-accuracy threshold on
the pairs (``pairs_best/*`` in ``vloc-eval``'s ``metrics.json``). With ``--by COLUMN`` (e.g.
``pair_kind`` of the synthetic ``pairs`` set) it also gives each baseline's ROC AUC of all
positives against each group of negatives, and of each group of positives against all
negatives, to see which kind of pair makes the set hard.

    python scripts/pairs_floor.py datasets/pairs_small/test.csv --by pair_kind --json outputs/pairs_floor.json
    python scripts/pairs_floor.py datasets/pairs_small/val.csv --baselines raw_pixels
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("pairs", nargs="+", help="pairs CSV(s) (image_a,image_b,label[,...])")
    parser.add_argument("--baselines", nargs="+", default=["raw_pixels", "hog", "orb_ransac"])
    parser.add_argument("--raw-size", type=int, nargs=2, default=[24, 32], metavar=("H", "W"))
    parser.add_argument("--hog-size", type=int, nargs=2, default=[48, 64], metavar=("H", "W"))
    parser.add_argument("--by", default=None, help="a CSV column to break ROC AUC down by (e.g. pair_kind)")
    parser.add_argument("--json", default=None, help="write the figures here (JSON)")
    args = parser.parse_args(argv)

    from vloc_runtime.formats import atomic_write_text

    from vloc_train.eval.baselines import build_baselines, describe_all, pair_distances
    from vloc_train.eval.files import read_images
    from vloc_train.eval.inputs import read_pair_set
    from vloc_train.metrics.pairs import auc_roc, evaluate_pairs

    baselines = build_baselines(args.baselines, args.raw_size, args.hog_size)
    report: dict[str, object] = {"command": " ".join([Path(sys.argv[0]).name] + (argv or sys.argv[1:])), "sets": {}}
    for csv_path in args.pairs:
        started = time.process_time()
        pair_set = read_pair_set(csv_path)
        images = read_images(list(dict.fromkeys(p for pair in pair_set.pairs for p in pair)))
        labels = pair_set.labels
        groups = [str(extra.get(args.by, "")) for extra in pair_set.extras] if args.by else []
        results: dict[str, dict[str, object]] = {}
        print(f"{csv_path}: {labels.size} pairs, {int(labels.sum())} positives")
        for baseline in baselines:
            distances = pair_distances(baseline, describe_all(baseline, images), pair_set.pairs)
            metrics = evaluate_pairs(labels, distances).metrics
            row: dict[str, object] = {key: float(metrics[key]) for key in ("auc_roc", "auc_pr", "accuracy", "recall_at_100p")}
            if groups:
                row["by"] = _breakdown(labels, distances, np.array(groups), auc_roc)
            results[baseline.name] = row
            print(f"  {baseline.name:<11} ROC AUC {row['auc_roc']:.3f}  PR AUC {row['auc_pr']:.3f}  "
                  f"best acc. {row['accuracy']:.3f}  R@100%P {row['recall_at_100p']:.3f}")
            for group, value in row.get("by", {}).items():
                print(f"      {args.by}={group:<22} ROC AUC {value:.3f}")
        report["sets"][str(csv_path)] = {"pairs": int(labels.size), "positives": int(labels.sum()),
                                         "cpu_s": round(time.process_time() - started, 1), "baselines": results}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.json, json.dumps(report, indent=2) + "\n")
    return 0


def _breakdown(labels: np.ndarray, distances: np.ndarray, groups: np.ndarray, auc_roc) -> dict[str, float]:
    """ROC AUC of each negative group against all positives, and each positive group against all negatives."""
    out: dict[str, float] = {}
    positive, negative = labels == 1, labels == 0
    for group in sorted(set(groups.tolist())):
        member = groups == group
        if (member & negative).any() and positive.any():
            chosen = positive | (member & negative)
        elif (member & positive).any() and negative.any():
            chosen = negative | (member & positive)
        else:
            continue
        out[group] = float(auc_roc(labels[chosen], distances[chosen]))
    return out


if __name__ == "__main__":
    raise SystemExit(main())
