"""Seed 000 Table I (the Siamese backbones): rows, the paper's figures and the Markdown table; scripts/table1_siamese.py and vloc-report call it.

See the script's docstring for the commands that produce the runs.
"""

from __future__ import annotations

import math

from vloc_train.run import tables

ROWS = [
    ("siamese_alexnet", "Siamese AlexNet"),
    ("siamese_googlenet", "Siamese GoogLeNet"),
    ("siamese_resnet", "Siamese ResNet"),
    ("siamese_yolov5", "Siamese YOLOv5"),
]
# Seed 000, Table I (accuracy, recall, specificity in %) and the text (ROC AUC, size).
PAPER: dict[str, dict[str, float | None]] = {
    "siamese_alexnet": {"accuracy": 93.0, "recall": 91.49, "specificity": 94.53, "auc_roc": None, "size_mb": None},
    "siamese_googlenet": {"accuracy": 83.61, "recall": 88.83, "specificity": 78.67, "auc_roc": None, "size_mb": None},
    "siamese_resnet": {"accuracy": 94.83, "recall": 96.42, "specificity": 92.27, "auc_roc": 0.9859, "size_mb": 98.0},
    "siamese_yolov5": {"accuracy": 93.0, "recall": 94.88, "specificity": 90.53, "auc_roc": 0.9812, "size_mb": 18.0},
}


def _number(value: object) -> float | None:
    return float(value) if isinstance(value, int | float) and math.isfinite(float(value)) else None


def _fixed(value: object, digits: int) -> str:
    number = _number(value)
    return "-" if number is None else f"{number:.{digits}f}"


def build_table(runs: dict[str, dict], stage: str = "test") -> str:
    header = (
        "| Network | Accuracy paper / ours | Recall paper / ours | Specificity paper / ours | ROC AUC paper / ours "
        "| PR AUC | Recall@100%P | threshold | seeds (n) | params | fp32 MB paper / ours | epochs | experiment |"
    )
    lines = [header, "|" + "---|" * 13]
    for key, label in ROWS:
        paper = PAPER[key]
        run = runs.get(key, {})

        def percent(metric: str, run: dict = run) -> str:
            return tables.stat_text(run, f"{stage}/{metric}", digits=2, scale=100, suffix="%")

        def fixed(metric: str, run: dict = run) -> str:
            return tables.stat_text(run, f"{stage}/{metric}", digits=4)

        params = _number(run.get("params"))
        cells = [
            label,
            f"{_fixed(paper['accuracy'], 2)}% / {percent('accuracy')}",
            f"{_fixed(paper['recall'], 2)}% / {percent('recall')}",
            f"{_fixed(paper['specificity'], 2)}% / {percent('specificity')}",
            f"{_fixed(paper['auc_roc'], 4)} / {fixed('auc_roc')}",
            fixed("auc_pr"),
            percent("recall_at_100p"),
            fixed("threshold"),
            tables.seeds_text(run) if run else "-",
            "-" if params is None else f"{params / 1e6:.2f} M",
            f"{_fixed(paper['size_mb'], 0)} / {'-' if params is None else f'{4 * params / 2**20:.1f}'}",
            str(run.get("epochs", "-")),
            str(run.get("experiment", "not run")),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    note = (
        f"\nOurs: the {stage} split, at the distance threshold chosen on validation (best accuracy). "
        "Paper: seed 000 Table I (Bonn subset + simulated images, 1800 validation pairs) and its text "
        "(ROC AUC, model sizes). fp32 MB = 4 bytes x parameters / 2^20. Ours: mean ± sample std over the seeds (n in 'seeds')."
    )
    for metric in ("accuracy", "auc_roc"):
        key = f"{stage}/{metric}"
        scale, unit, digits = (100, " pts", 2) if metric == "accuracy" else (1, "", 4)
        note += "\n" + tables.notes_block(tables.spread_notes(runs, ROWS, key, scale=scale, unit=unit, digits=digits), key).strip("\n")
    return "\n".join(lines) + "\n" + note + "\n"
