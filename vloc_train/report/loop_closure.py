"""The loop-closure table of issue 11: every Siamese run scored on the same pair sets, beside its floors.

Each training run found under the given folders (its ``metrics.json`` says ``task: siamese``; its
``best_checkpoint`` is loaded) is scored on every named pair set -- typically the synthetic test split
and Nordland's held-out places -- by the same functions as ``vloc-eval pairs=CSV``
(:mod:`vloc_train.eval.files`). A row is an experiment; its runs are its seeds (one per seed, as in
:mod:`vloc_train.run.tables`), shown as mean +- sample std and n. The classical floors (raw pixels,
HOG, ORB + RANSAC) have no seed: they are scored once per set, in the same run.

``scripts/table_loop_closure.py`` is the command; see its docstring for the runs it expects.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from vloc_runtime.formats import atomic_write_bytes

from vloc_train.eval.files import FileEvalSettings, MethodScores, load_images, score_baselines, score_network
from vloc_train.eval.inputs import PairSet, read_pair_set
from vloc_train.run import tables

SCRIPT = "table_loop_closure"
# (metric key, column title); pairs_best/* is each method at its best threshold on the set, the only
# threshold a floor has; pairs/accuracy is the network at the threshold its validation chose.
COLUMNS = (
    ("pairs_best/auc_roc", "ROC AUC"),
    ("pairs_best/auc_pr", "PR AUC"),
    ("pairs_best/recall_at_100p", "R@100%P"),
    ("pairs/accuracy", "acc. @ own thr."),
    ("retrieval/recall_at_1", "R@1"),
    ("retrieval/recall_at_5", "R@5"),
    ("retrieval/recall_at_10", "R@10"),
)
HEADLINE = "pairs_best/auc_roc"


@dataclass(frozen=True)
class NamedPairs:
    """A pairs CSV under the name its table section carries (``nordland``, ``synthetic``)."""

    name: str
    pairs: PairSet


def parse_pair_sets(specs: Sequence[str]) -> list[NamedPairs]:
    """``NAME=CSV`` arguments -> the pair sets, read and checked; a bad spec names itself."""
    named = []
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--pairs {spec!r}: expected NAME=CSV, e.g. nordland=datasets/nordland_pairs/test.csv")
        if any(existing.name == name for existing in named):
            raise ValueError(f"--pairs {spec!r}: the name {name!r} is given twice")
        named.append(NamedPairs(name, read_pair_set(path)))
    if not named:
        raise ValueError("no pair set: give at least one --pairs NAME=CSV")
    return named


def siamese_rows(paths: Sequence[Path]) -> dict[str, tables.RowRuns]:
    """Experiment -> its Siamese training runs under ``paths`` (one per seed; debug runs are not rows)."""

    def experiment_of(metrics: dict[str, Any]) -> str:
        is_run = metrics.get("task") == "siamese" and metrics.get("best_checkpoint")
        return str(metrics.get("experiment", "")) if is_run else ""

    return tables.gather_runs(paths, [], SCRIPT, merge_suffix="", row_of=experiment_of)


def _row_order(name: str, runs: tables.RowRuns) -> tuple[int, str]:
    tags = runs.runs[0].get("tags") or []
    rank = 0 if name.startswith("quickstart") else 1 if "seed000" in tags else 2
    return rank, name


@dataclass
class Scored:
    """One method (a training run's network, or a floor) on one pair set."""

    row: str
    pair_set: str
    seed: Any
    metrics: dict[str, Any]
    checkpoint: str = ""
    cpu_s: float | None = None


def score_rows(rows: dict[str, tables.RowRuns], pair_sets: Sequence[NamedPairs], settings: FileEvalSettings,
               on_run: Callable[[str], None] | None = None) -> list[Scored]:  # fmt: skip
    """Every run of every row, then every floor, on every pair set."""
    from vloc_train.lit.base import load_module_from_checkpoint

    scored: list[Scored] = []
    for named in pair_sets:
        images = load_images(named.pairs, named.pairs.retrieval)
        for row in sorted(rows, key=lambda name: _row_order(name, rows[name])):
            for run in rows[row].runs:
                checkpoint = Path(run["best_checkpoint"])
                if not checkpoint.is_file():
                    raise FileNotFoundError(f"{run['_file']}: its best_checkpoint {checkpoint} does not exist")
                if on_run is not None:
                    on_run(f"{named.name}: {row} seed {run.get('seed')}")
                module = load_module_from_checkpoint(checkpoint, "siamese")
                network = score_network(module, images, named.pairs, named.pairs.retrieval, settings)
                scored.append(Scored(row, named.name, run.get("seed"), network.metrics, str(checkpoint), run.get("cpu_s")))
        if on_run is not None:
            on_run(f"{named.name}: floors ({', '.join(settings.baselines)})")
        for floor in score_baselines(images, named.pairs, named.pairs.retrieval, settings):
            scored.append(Scored(floor.name, named.name, None, {**floor.metrics, **_notes(floor)}))
    return scored


def _notes(floor: MethodScores) -> dict[str, Any]:
    return {"notes": floor.notes} if floor.notes else {}


def _spread(records: Sequence[Scored], key: str) -> tables.Spread | None:
    values = [float(r.metrics[key]) for r in records if isinstance(r.metrics.get(key), int | float) and math.isfinite(float(r.metrics[key]))]
    return tables.spread(values) if values else None


def _cell(records: Sequence[Scored], key: str) -> str:
    found = _spread(records, key)
    return "n/a" if found is None else found.text(3)


def _grouped(scored: Sequence[Scored], pair_set: str) -> dict[str, list[Scored]]:
    groups: dict[str, list[Scored]] = {}
    for record in scored:
        if record.pair_set == pair_set:
            groups.setdefault(record.row, []).append(record)
    return groups


def build_table(scored: Sequence[Scored], pair_sets: Sequence[NamedPairs], floors: Sequence[str]) -> str:
    """Markdown: one section per pair set; a row per experiment (mean +- std over its seeds), then the floors."""
    out: list[str] = []
    for named in pair_sets:
        groups = _grouped(scored, named.name)
        labels = named.pairs.labels
        out.append(f"### {named.name}: `{named.pairs.source}` ({labels.size} pairs, {int(labels.sum())} true)\n")
        header = "| method | seeds (n) | " + " | ".join(title for _, title in COLUMNS) + " | training CPU s (mean) |"
        out += [header, "|---" * (len(COLUMNS) + 3) + "|"]
        for row, records in groups.items():
            seeds = ", ".join("-" if r.seed is None else str(r.seed) for r in records)
            cpu = [r.cpu_s for r in records if isinstance(r.cpu_s, int | float)]
            cpu_text = f"{sum(cpu) / len(cpu):.0f}" if cpu else "-"
            count = f"{len(records)} ({seeds})" if row not in floors else "floor"
            out.append(f"| {row} | {count} | " + " | ".join(_cell(records, key) for key, _ in COLUMNS) + f" | {cpu_text} |")
        out.append("")
        out += [f"- {line}" for line in comparisons(groups, floors)]
        notes = [f"{row}: {note}" for row in floors for record in groups.get(row, []) for note in record.metrics.get("notes", [])]
        out += [f"- {note}" for note in notes]
        out.append("")
    return "\n".join(out)


def comparisons(groups: dict[str, list[Scored]], floors: Sequence[str], key: str = HEADLINE) -> list[str]:
    """Each trained row against the best floor in ``key``: above it outside the seed spread, within it, or below."""
    floor_values = {row: _spread(groups[row], key) for row in floors if row in groups}
    floor_values = {row: value for row, value in floor_values.items() if value is not None}
    if not floor_values:
        return []
    best_floor, best = max(floor_values.items(), key=lambda item: item[1].mean)
    lines = []
    for row, records in groups.items():
        if row in floors:
            continue
        found = _spread(records, key)
        if found is None:
            continue
        if found.std is None:
            verdict = "one seed, so no spread to judge by"
        elif found.mean - found.std > best.mean:
            verdict = "above it by more than the seed spread"
        elif found.mean + found.std < best.mean:
            verdict = "below it by more than the seed spread"
        else:
            verdict = "within the seed spread of it"
        raw = floor_values.get("raw_pixels")
        against_raw = "" if raw is None else f"; raw pixels {raw.mean:.3f} ({'above' if found.mean > raw.mean else 'not above'})"
        lines.append(f"{row}: {key} {found.text(3)} against the best floor, {best_floor} {best.mean:.3f}: {verdict}{against_raw}")
    return lines


def records_json(scored: Sequence[Scored]) -> list[dict[str, Any]]:
    keys = [key for key, _ in COLUMNS]
    return [{"row": r.row, "pair_set": r.pair_set, "seed": r.seed, "checkpoint": r.checkpoint, "cpu_s": r.cpu_s,
             **{key: r.metrics.get(key) for key in keys}, **({"notes": r.metrics["notes"]} if "notes" in r.metrics else {})}
            for r in scored]  # fmt: skip


def plot(scored: Sequence[Scored], pair_sets: Sequence[NamedPairs], floors: Sequence[str], path: Path) -> Path:
    """ROC AUC and R@1 per row and pair set, the seeds' spread as error bars, the floors as dashed lines."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    metrics = (("pairs_best/auc_roc", "ROC AUC"), ("retrieval/recall_at_1", "Recall@1"))
    figure, axes = plt.subplots(len(metrics), len(pair_sets), figsize=(4.5 * len(pair_sets), 3.6 * len(metrics)), squeeze=False)
    for column, named in enumerate(pair_sets):
        groups = _grouped(scored, named.name)
        trained = [row for row in groups if row not in floors]
        for line, (key, title) in enumerate(metrics):
            axis = axes[line][column]
            spreads = [_spread(groups[row], key) for row in trained]
            means = [s.mean if s else np.nan for s in spreads]
            errors = [(s.std or 0.0) if s else 0.0 for s in spreads]
            axis.barh(range(len(trained)), means, xerr=errors, color="tab:blue", alpha=0.8, capsize=3)
            for index, floor in enumerate(row for row in floors if row in groups):
                value = _spread(groups[floor], key)
                if value is not None:
                    axis.axvline(value.mean, linestyle="--", color=f"C{index + 1}", label=f"{floor} {value.mean:.3f}")
            axis.set_yticks(range(len(trained)), trained, fontsize=8)
            axis.invert_yaxis()
            axis.set(xlim=(0, 1), xlabel=title, title=f"{named.name}: {title}")
            axis.legend(fontsize=7, loc="lower right")
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110)
    plt.close(figure)
    atomic_write_bytes(path, buffer.getvalue())
    return path
