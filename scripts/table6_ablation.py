#!/usr/bin/env python
"""Gather the detection ablation (seed 002, Table 6) into one Markdown table, the paper beside ours.

Reads every ``metrics.json`` under the given folders (a ``vloc-train -m`` multirun folder,
run folders, or the files themselves) and, optionally, a ``vloc-bench`` ``bench.json`` for
FPS and size. Rows are matched by experiment name (``lightv8n`` and ``lightv8n_cpu`` are
both the Lightv8n row); a row that ran with several seeds shows mean ± std over them and n,
and the notes under the table name the rows whose difference is within that spread.

    vloc-train -m experiment=yolov8n_cpu,wiou_v8n_cpu,gdetect_v8n_cpu,trim_v8n_cpu,lightv8n_cpu seed=1,2,3
    vloc-bench bench.models=[yolov8n,wiou_v8n,gdetect_v8n,trim_v8n,lightv8n] bench.imgsz=[320,640]
    python scripts/table6_ablation.py multirun/2026-12-14/ --bench outputs/bench/<time>/bench.json --out table6.md

The paper's text gives its Table 6 only as changes against YOLOv8n (the table's numbers
are not in the text we have); those are printed beside our changes against our YOLOv8n.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vloc_train.report.table6_ablation import PAPER, ROWS, build_table, percent, table_text  # noqa: F401  (the table lives in the library)
from vloc_train.run.tables import bench_rows, emit_table, seed_summaries


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("runs", nargs="+", type=Path, help="multirun / run folders or metrics.json files")
    parser.add_argument("--bench", type=Path, default=None, help="bench.json from vloc-bench (FPS, size, GFLOPs)")
    parser.add_argument("--bench-imgsz", type=int, default=None, help="use the bench rows at this input size (default: first per model)")
    parser.add_argument("--stage", choices=("test", "val"), default="test", help="which split's metrics to show (default test)")
    parser.add_argument("--out", type=Path, default=None, help="write the Markdown table here (default: stdout)")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows as JSON")
    args = parser.parse_args(argv)
    metrics = seed_summaries(args.runs, ROWS, "table6_ablation", paper_tag="seed002")
    if not metrics:
        print("error: no metrics.json of the ablation experiments found", file=sys.stderr)
        return 2
    text, records = table_text(metrics, bench_rows(args.bench, args.bench_imgsz), args.stage)
    emit_table(text, records, args.out, args.json, [label for name, label in ROWS if name not in metrics])
    return 0


if __name__ == "__main__":
    sys.exit(main())
