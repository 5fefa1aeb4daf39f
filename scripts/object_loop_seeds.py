"""The object-loop table over seeds: mean +- sample std of several ``object_loop_table.py`` runs, row by row.

Each run (``<out>/object_loops.json``) is one seed: a detector and a Siamese model trained with that seed,
scored by ``scripts/object_loop_table.py`` on the same split. Rows are matched by (boxes, dynamic,
lighting, method); every run must have the same rows, split and query counts, or the script refuses
(a row missing from one run would otherwise be averaged over fewer seeds without saying so).

    python scripts/object_loop_seeds.py outputs/object_loops_s0 outputs/object_loops_s1 outputs/object_loops_s2 \\
        --out docs/reports/object_loops_3seeds.md

Writes the Markdown table and, beside it, a JSON with each row's per-seed values.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from vloc_runtime.formats import atomic_write_text

KEY = ("boxes", "dynamic", "lighting", "method")
METRICS = ("precision", "recall", "max_recall_at_full_precision", "pr_auc")


def read_run(path: Path) -> dict:
    path = path / "object_loops.json" if path.is_dir() else path
    if not path.is_file():
        raise SystemExit(f"error: {path}: no object_loops.json (run scripts/object_loop_table.py --out DIR first)")
    record = json.loads(path.read_text())
    return {"path": str(path), "split": record["split"], "dataset": record["dataset"], "detector": record["detector"],
            "siamese": record["siamese"], "rows": {tuple(row[k] for k in KEY): row for row in record["rows"]}}


def combine(runs: list[dict]) -> list[dict]:
    """One row per key: each metric's per-seed values, mean and sample std (0 for one run)."""
    first = runs[0]
    for run in runs[1:]:
        if (run["split"], run["dataset"]) != (first["split"], first["dataset"]):
            raise SystemExit(f"error: {run['path']} scores {run['dataset']}:{run['split']}, "
                             f"{first['path']} {first['dataset']}:{first['split']}")
        if set(run["rows"]) != set(first["rows"]):
            missing = sorted(set(first["rows"]) ^ set(run["rows"]))[0]
            raise SystemExit(f"error: {run['path']} and {first['path']} differ in their rows, e.g. {' / '.join(missing)}")
    out = []
    for key, row in first["rows"].items():
        queries = {(run["rows"][key]["queries"], run["rows"][key]["positives"]) for run in runs}
        if len(queries) != 1:
            raise SystemExit(f"error: row {' / '.join(key)} has different query counts across runs: {sorted(queries)}")
        combined = dict(zip(KEY, key), queries=row["queries"], positives=row["positives"])
        for metric in METRICS:
            values = [float(run["rows"][key][metric]) for run in runs]
            combined[metric] = {"values": values, "mean": statistics.fmean(values),
                                "std": statistics.stdev(values) if len(values) > 1 else 0.0}
        out.append(combined)
    return out


def to_markdown(rows: list[dict], runs: list[dict]) -> str:
    lines = [f"{len(runs)} runs (seeds), mean ± sample std; split `{runs[0]['split']}` of `{runs[0]['dataset']}`:", ""]
    lines += [f"- run {i}: detector `{run['detector']}`, Siamese `{run['siamese']}`" for i, run in enumerate(runs)]
    lines += ["", "| boxes | dynamic | lighting | method | precision | recall | max recall @ P=1 | PR-AUC | positives |",
              "|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        cells = " | ".join(f"{row[m]['mean']:.3f} ± {row[m]['std']:.3f}" for m in METRICS)
        lines.append(f"| {row['boxes']} | {row['dynamic']} | {row['lighting']} | {row['method']} | {cells} | "
                     f"{row['positives']}/{row['queries']} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, nargs="+", help="object_loop_table.py output folders (or their object_loops.json)")
    parser.add_argument("--out", type=Path, required=True, help="the Markdown file (the JSON goes beside it)")
    args = parser.parse_args(argv)
    runs = [read_run(path) for path in args.runs]
    rows = combine(runs)
    atomic_write_text(args.out, to_markdown(rows, runs))
    record = {"runs": [{k: run[k] for k in ("path", "detector", "siamese")} for run in runs], "rows": rows}
    atomic_write_text(args.out.with_suffix(".json"), json.dumps(record, indent=2) + "\n")
    print(f"-> {args.out}, {args.out.with_suffix('.json')} ({len(runs)} runs, {len(rows)} rows)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
