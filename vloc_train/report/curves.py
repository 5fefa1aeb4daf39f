"""The report's plots: training curves from a run's logs, and PR curves from the scores a run saved.

Scalars come from the run's CSV log (``<run>/csv/metrics.csv``, Lightning's CSVLogger) and,
when a run has none, from its TensorBoard event files (``<run>/tensorboard/``). Siamese PR
curves are recomputed from ``plots/test_scores.csv`` (what the run scored) with the project's
own ``vloc_train.metrics.pairs.pr_curve``, so the curves of several runs share one axes.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# A scalar series: global steps and values, in step order.
Series = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class RunCurves:
    """One run's logged scalars, labelled for a legend."""

    label: str
    scalars: dict[str, Series]
    source: str  # "csv", "tensorboard" or "none"
    monitor: str | None


def read_csv_scalars(path: Path) -> dict[str, Series]:
    """Every numeric column of a Lightning CSVLogger file against its ``step`` column."""
    values: dict[str, list[tuple[float, float]]] = {}
    with path.open(newline="") as handle:
        for row in csv.DictReader(handle):
            step_text = row.get("step") or ""
            try:
                step = float(step_text)
            except ValueError:
                continue
            for key, text in row.items():
                if key in ("step", "epoch") or key is None or not text:
                    continue
                try:
                    number = float(text)
                except ValueError:
                    continue
                if math.isfinite(number):
                    values.setdefault(key, []).append((step, number))
    return {key: _series(points) for key, points in values.items()}


def read_tensorboard_scalars(directory: Path) -> dict[str, Series]:
    """Every scalar tag in the event files under ``directory`` (TensorBoard's own reader)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    values: dict[str, list[tuple[float, float]]] = {}
    for events in sorted(directory.glob("events.out.tfevents.*")):
        accumulator = EventAccumulator(str(events), size_guidance={"scalars": 0})
        accumulator.Reload()
        for tag in accumulator.Tags().get("scalars", []):
            values.setdefault(tag, []).extend((float(event.step), float(event.value)) for event in accumulator.Scalars(tag))
    return {key: _series(points) for key, points in values.items()}


def _series(points: list[tuple[float, float]]) -> Series:
    ordered = sorted(points, key=lambda point: point[0])
    return np.array([step for step, _ in ordered]), np.array([value for _, value in ordered])


def run_curves(directory: Path, label: str, monitor: str | None) -> RunCurves:
    csv_file = directory / "csv" / "metrics.csv"
    if csv_file.is_file():
        return RunCurves(label, read_csv_scalars(csv_file), "csv", monitor)
    if (directory / "tensorboard").is_dir():
        return RunCurves(label, read_tensorboard_scalars(directory / "tensorboard"), "tensorboard", monitor)
    return RunCurves(label, {}, "none", monitor)


def _first(scalars: dict[str, Series], keys: Sequence[str]) -> tuple[str, Series] | None:
    """The logged series among ``keys`` with the most points (a short run logs more epoch than step losses), earlier keys on ties."""
    logged = [(key, scalars[key]) for key in keys if key in scalars and len(scalars[key][0])]
    return max(logged, key=lambda item: len(item[1][0])) if logged else None


def _png(figure) -> bytes:
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100, bbox_inches="tight")
    plt.close(figure)
    return buffer.getvalue()


def training_curves_png(runs: Sequence[RunCurves], title: str) -> bytes | None:
    """Training loss, validation loss and each run's monitored metric against the global step; None if no run logged any."""
    panels = [
        ("training loss", ("train/loss_step", "train/loss", "train/loss_epoch")),
        ("validation loss", ("val/loss",)),
        ("monitored metric", ()),
    ]
    if not any(_first(run.scalars, keys or ((run.monitor,) if run.monitor else ())) for run in runs for _, keys in panels):
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    for axis, (name, keys) in zip(axes, panels):
        tags = set()
        for run in runs:
            found = _first(run.scalars, keys or ((run.monitor,) if run.monitor else ()))
            if found is None:
                continue
            tag, (steps, values) = found
            tags.add(tag)
            axis.plot(steps, values, marker="." if len(steps) < 30 else None, linewidth=1.0, label=run.label)
        axis.set(title=f"{name} ({', '.join(sorted(tags)) or 'not logged'})", xlabel="global step")
        axis.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    if not handles:
        handles, labels = axes[2].get_legend_handles_labels()
    if handles:
        figure.legend(handles, labels, loc="lower center", ncol=min(4, len(labels)), fontsize=8, bbox_to_anchor=(0.5, -0.12))
    figure.suptitle(title)
    return _png(figure)


def read_pair_scores(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(labels, distances) of a run's ``<stage>_scores.csv`` (``image_a,image_b,label,distance``)."""
    labels, distances = [], []
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        if reader.fieldnames is None or not {"label", "distance"} <= set(reader.fieldnames):
            raise ValueError(f"{path}: expected columns label and distance, found {reader.fieldnames}")
        for row in reader:
            labels.append(int(row["label"]))
            distances.append(float(row["distance"]))
    return np.array(labels), np.array(distances)


def pairs_pr_png(scores: Sequence[tuple[str, Path]], title: str) -> bytes | None:
    """PR curves (precision against recall over the distance threshold) of several runs' pair scores on one axes."""
    from vloc_train.metrics.pairs import average_precision, pr_curve

    curves = []
    for label, path in scores:
        labels, distances = read_pair_scores(path)
        if labels.sum() == 0:
            continue
        precision, recall, _ = pr_curve(labels, distances)
        curves.append((f"{label} (AP {average_precision(labels, distances):.3f})", recall, precision))
    if not curves:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 5))
    for label, recall, precision in curves:
        # Drawn as the run's own PR plot (vloc_train.lit.siamese): a step curve from precision 1 at recall 0.
        axis.step(np.r_[0.0, recall], np.r_[1.0, precision], where="pre", linewidth=1.0, label=label)
    axis.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02), title=title)
    axis.grid(alpha=0.3)
    axis.legend(fontsize=7, loc="lower left")
    return _png(figure)
