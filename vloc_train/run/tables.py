"""Gathering runs into the paper tables: the newest metrics.json per table row, and vloc-bench rows.

Used by scripts/table1_siamese.py, table2_segmentation.py, table4_baselines.py and table6_ablation.py. A row is an
experiment name without its ``_cpu`` suffix (``lightv8n`` and ``lightv8n_cpu`` are the same row),
or, failing that, the row label the experiment puts in its ``tags``.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

from vloc_runtime.formats import atomic_write_text


def newest_metrics(
    paths: Sequence[Path], rows: Sequence[tuple[str, str]], script: str = "tables", merge_suffix: str = "_cpu"
) -> dict[str, dict]:
    """Row name -> the newest metrics.json (by modification time) among ``paths`` (files or folders, searched recursively).

    ``rows`` are (experiment name, label) pairs; an experiment named row + ``merge_suffix`` counts as the
    row (pass "" to keep ``_cpu`` runs apart). Each result carries ``_file``, the file it came from.
    A missing path or a file that is not JSON stops with a message naming it.
    """
    names = dict(rows)
    labels = {label: name for name, label in rows}
    found: dict[str, tuple[float, dict]] = {}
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
            name = str(metrics.get("experiment", "")).removesuffix(merge_suffix)
            if name not in names:
                name = next((labels[tag] for tag in metrics.get("tags", []) if tag in labels), "")
            if not name:
                continue
            stamp = file.stat().st_mtime
            if name not in found or stamp > found[name][0]:
                found[name] = (stamp, {**metrics, "_file": str(file)})
    return {name: metrics for name, (_, metrics) in found.items()}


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
