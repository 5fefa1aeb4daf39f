"""Gathering runs into the paper tables: every seed of a row pooled (mean +- std, n), and vloc-bench rows.

Used by scripts/table1_siamese.py, table2_segmentation.py, table4_baselines.py and table6_ablation.py. A row is an
experiment name without its ``_cpu`` suffix (``lightv8n`` and ``lightv8n_cpu`` are the same row),
or, failing that, the row label the experiment puts in its ``tags`` -- and then, when the table names its
paper (``paper_tag="seed002"``), only with that paper's tag beside it: ``objects_yolov8n_cpu`` (tags
``seed001, YOLOv8n``) is a detector of another paper, not Table 6's YOLOv8n row.

A row holds one run per seed (``vloc-train -m experiment=A,B seed=1,2,3``): when a seed ran more than
once the newest run of it counts, and runs of another config than the row's newest run (a different
``config_hash_without_seed``: other epochs, another image size) are left out with a warning rather than
averaged in. Debug runs (``<experiment>_debug_fdr`` ...) are never rows. Numbers are the mean over the
seeds, the spread their sample standard deviation (n - 1), so a difference between two rows can be
compared with it (``spread_notes``).
"""

from __future__ import annotations

import json
import math
import re
import statistics
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vloc_runtime.formats import atomic_write_text

_DEBUG_RUN = re.compile(r"_debug_(fdr|limit|overfit)$")


@dataclass(frozen=True)
class Spread:
    """One metric over a row's seeds: mean, sample standard deviation (None for one seed) and n."""

    mean: float
    std: float | None
    n: int

    def text(self, digits: int = 3, scale: float = 1.0, suffix: str = "") -> str:
        """``0.548 ± 0.012`` (n >= 2) or ``0.548`` (one seed), each value times ``scale``."""
        mean = f"{self.mean * scale:.{digits}f}{suffix}"
        return mean if self.std is None else f"{mean} ± {self.std * scale:.{digits}f}"


def spread(values: Sequence[float]) -> Spread:
    numbers = [float(value) for value in values]
    return Spread(statistics.fmean(numbers), statistics.stdev(numbers) if len(numbers) > 1 else None, len(numbers))


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(float(value)) else None


@dataclass
class RowRuns:
    """The runs of one table row, one per seed, in seed order."""

    runs: list[dict[str, Any]]
    left_out: list[str] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.runs)

    @property
    def seeds(self) -> list[Any]:
        return [run.get("seed") for run in self.runs]

    @property
    def files(self) -> list[str]:
        return [run["_file"] for run in self.runs]

    def spread(self, key: str) -> Spread | None:
        """The metric over the seeds that report it as a finite number; None when none does."""
        values = [number for number in (_number(run.get(key)) for run in self.runs) if number is not None]
        return spread(values) if values else None

    def summary(self) -> dict[str, Any]:
        """One mapping in the shape of a metrics.json: each stage metric (``test/map50``...) is its mean over
        the seeds, everything else (params, epochs, experiment) the newest run's.

        ``_spread`` holds each stage metric's ``Spread``; ``_n``, ``_seeds``, ``_files`` and ``_file``
        (the newest run's) say where the numbers came from.
        """
        newest = max(self.runs, key=lambda run: run["_mtime"])
        merged: dict[str, Any] = dict(newest)
        spreads: dict[str, Spread] = {}
        for key in {key for run in self.runs for key in run if "/" in key}:
            summary = self.spread(key)
            if summary is not None:
                spreads[key] = summary
                merged[key] = summary.mean
        merged.update(_n=self.n, _seeds=self.seeds, _files=self.files, _file=newest["_file"], _spread=spreads)
        return merged


def _row_of(metrics: dict[str, Any], names: dict[str, str], labels: dict[str, str], merge_suffix: str, paper_tag: str) -> str:
    experiment = str(metrics.get("experiment", ""))
    name = experiment.removesuffix(merge_suffix) if merge_suffix else experiment
    if name in names:
        return name
    tags = metrics.get("tags") or []
    if paper_tag and paper_tag not in tags:
        return ""
    return next((labels[tag] for tag in tags if tag in labels), "")


def gather_runs(
    paths: Sequence[Path],
    rows: Sequence[tuple[str, str]],
    script: str = "tables",
    merge_suffix: str = "_cpu",
    paper_tag: str = "",
    row_of: Callable[[dict[str, Any]], str] | None = None,
) -> dict[str, RowRuns]:
    """Row name -> its runs among ``paths`` (files or folders, searched recursively), one per seed.

    ``rows`` are (experiment name, label) pairs; an experiment named row + ``merge_suffix`` counts as the
    row (pass "" to keep ``_cpu`` runs apart); a run of another name joins a row by its label tag only when
its tags also hold ``paper_tag`` (when given). ``row_of`` (metrics -> row name, "" for none) replaces
    that matching, for a table whose rows are not known in advance. Debug runs are never rows. Each run
    carries ``_file``, the file it came from.
    A missing path or a file that is not JSON stops with a message naming it.
    """
    names = dict(rows)
    labels = {label: name for name, label in rows}
    found: dict[str, list[dict[str, Any]]] = {}
    for path in paths:
        if not path.exists():
            raise SystemExit(f"{script}: error: {path}: not found")
        files = [path] if path.is_file() else sorted(path.rglob("metrics.json"))
        if not files:
            print(f"warning: no metrics.json under {path}", file=sys.stderr)
        for file in files:
            try:
                metrics = json.loads(file.read_text())
            except json.JSONDecodeError as error:
                raise SystemExit(f"{script}: error: {file}: not valid JSON ({error})") from None
            if _DEBUG_RUN.search(str(metrics.get("experiment", ""))):
                continue
            name = row_of(metrics) if row_of is not None else _row_of(metrics, names, labels, merge_suffix, paper_tag)
            if name:
                found.setdefault(name, []).append({**metrics, "_file": str(file), "_mtime": file.stat().st_mtime})
    return {name: _one_run_per_seed(name, runs, script) for name, runs in found.items()}


def _one_run_per_seed(name: str, runs: list[dict[str, Any]], script: str) -> RowRuns:
    runs = sorted(runs, key=lambda run: run["_mtime"], reverse=True)
    # The row's config is its newest run's; runs recorded before the seedless hash existed match any.
    config = runs[0].get("config_hash_without_seed")
    left_out: list[str] = []
    by_seed: dict[Any, dict[str, Any]] = {}
    for run in runs:
        other = run.get("config_hash_without_seed")
        if config is not None and other is not None and other != config:
            left_out.append(f"{run['_file']} (another config: {other} != {config})")
        elif run.get("seed") in by_seed:
            left_out.append(f"{run['_file']} (seed {run.get('seed')} again; the newest run of it counts)")
        else:
            by_seed[run.get("seed")] = run
    if left_out:
        print(f"{script}: warning: row {name}: left out {len(left_out)} run(s): " + "; ".join(left_out), file=sys.stderr)
    kept = sorted(by_seed.values(), key=lambda run: (run.get("seed") is None, str(run.get("seed")).zfill(12)))
    return RowRuns(runs=kept, left_out=left_out)


def seed_summaries(
    paths: Sequence[Path],
    rows: Sequence[tuple[str, str]],
    script: str = "tables",
    merge_suffix: str = "_cpu",
    paper_tag: str = "",
) -> dict[str, dict[str, Any]]:
    """Row name -> ``RowRuns.summary()``: the metrics.json shape the table scripts read, pooled over seeds."""
    return {name: row.summary() for name, row in gather_runs(paths, rows, script, merge_suffix, paper_tag).items()}


def stat_text(summary: dict[str, Any] | None, key: str, digits: int = 3, scale: float = 1.0, suffix: str = "", missing: str = "-") -> str:
    """A table cell: the row's mean (± std over seeds when there are several) of ``key``."""
    if not summary:
        return missing
    spread_ = _spread_of(summary, key)
    return missing if spread_ is None else spread_.text(digits, scale, suffix)


def _spread_of(summary: dict[str, Any], key: str) -> Spread | None:
    found = (summary.get("_spread") or {}).get(key)
    if found is None and _number(summary.get(key)) is not None:
        found = Spread(float(summary[key]), None, 1)  # a plain metrics.json (no pooling)
    return found


def seeds_text(summary: dict[str, Any] | None) -> str:
    """``3 (1, 2, 3)``: how many seeds a row pools, and which."""
    if not summary:
        return "0"
    seeds = summary.get("_seeds") or []
    return f"{summary.get('_n', len(seeds))} ({', '.join('?' if seed is None else str(seed) for seed in seeds)})"


def spread_notes(summaries: dict[str, dict[str, Any]], rows: Sequence[tuple[str, str]], key: str, scale: float = 1.0,
                 unit: str = "", digits: int = 1) -> list[str]:  # fmt: skip
    """Pairs of rows whose difference in ``key`` is within their spread: |mean a - mean b| <= std a + std b.

    Such a difference cannot be told from the seed-to-seed noise. Rows with one seed have no
    spread; they are listed once, since no difference to them can be judged.
    """
    spreads = {name: _spread_of(summaries[name], key) for name, _ in rows if name in summaries}
    labels = dict(rows)
    notes: list[str] = []
    names = [name for name, _ in rows if spreads.get(name) is not None]
    for index, first in enumerate(names):
        for second in names[index + 1:]:
            a, b = spreads[first], spreads[second]
            assert a is not None and b is not None
            if a.std is None or b.std is None:
                continue
            difference = abs(a.mean - b.mean)
            if difference <= a.std + b.std:
                notes.append(
                    f"{labels[first]} vs {labels[second]}: {key} differs by {difference * scale:.{digits}f}{unit}, "
                    f"within their spread (± {a.std * scale:.{digits}f} and ± {b.std * scale:.{digits}f}{unit}, n = {a.n} and {b.n})"
                )
    single = [labels[name] for name in names if spreads[name] is not None and spreads[name].std is None]  # type: ignore[union-attr]
    if single:
        notes.append(f"one seed only (spread unknown, differences to them cannot be judged): {', '.join(single)}")
    return notes


def notes_block(notes: list[str], key: str) -> str:
    if not notes:
        return f"\nEvery difference in {key} between rows with several seeds exceeds their spread (sum of the two std).\n"
    return "\n" + f"Differences in {key} within the seed-to-seed spread (|mean a - mean b| <= std a + std b):\n" + "".join(f"- {note}\n" for note in notes)


def bench_rows(path: Path | None, imgsz: int | None) -> dict[str, dict]:
    """Model name -> its first vloc-bench row (at input size ``imgsz`` when given) from a bench.json."""
    if path is None:
        return {}
    rows: dict[str, dict] = {}
    for row in json.loads(path.read_text()).get("rows", []):
        if imgsz is None or int(row["imgsz"][0]) == imgsz:
            rows.setdefault(row["model"], row)
    return rows


def emit_table(text: str, records: list[dict], out: Path | None, json_out: Path | None, missing: Sequence[str]) -> None:
    """Print the Markdown table (or write it to ``out``), write its records as JSON, and say which rows had no run."""
    if out:
        atomic_write_text(out, text)
    else:
        print(text)
    if json_out:
        atomic_write_text(json_out, json.dumps(records, indent=2) + "\n")
    if missing:
        print(f"warning: no run found (no metrics.json) for {', '.join(missing)}", file=sys.stderr)
