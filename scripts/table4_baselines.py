#!/usr/bin/env python
"""Gather the detector comparison (seed 002, Table 4) into one Markdown table, the paper's figures beside ours.

Reads every ``metrics.json`` under the given folders (a ``vloc-train -m`` multirun folder, run
folders, or the files themselves) and, optionally, a ``vloc-bench`` ``bench.json`` for params,
GFLOPs, size and FPS. Rows are matched by experiment name (``yolov6n`` and ``yolov6n_cpu`` are
both the YOLOv6n row); a row that ran with several seeds shows mean ± std over them and n, and
the notes under the table name the rows whose difference is within that spread. A row with no
run stays in the table with "not trained" in its metric cells.

    vloc-train -m experiment=yolov3_tiny_cpu,yolov5n_markers_cpu,yolov6n_cpu,yolov7_tiny_cpu,yolov8n_cpu,lightv8n_cpu seed=1,2,3
    vloc-bench bench.models=[yolov3_tiny,yolov5n_markers,yolov6n,yolov7_tiny,yolov8n,lightv8n] bench.imgsz=[320,640]
    python scripts/table4_baselines.py multirun/2026-12-14/ --bench outputs/bench/<time>/bench.json --bench-imgsz 640 --out table4.md

The paper's Table 4 values of P, R, mAP and FPS are not in the text we have; its column gives the
official size of each network (REFERENCE.md: params and GFLOPs at 640, nc = 80) and what the text
states. Ours are at the markers set's nc = 13.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vloc_train.report.table4_baselines import NOT_TRAINED, PAPER, ROWS, build_table, table_text  # noqa: F401  (the table lives in the library)
from vloc_train.run import tables


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    parser.add_argument(
        "runs",
        nargs="*",
        type=Path,
        help="multirun / run folders or metrics.json files (none: cost columns only)",
    )
    parser.add_argument(
        "--bench", type=Path, default=None, help="bench.json from vloc-bench (params, GFLOPs, size, FPS)"
    )
    parser.add_argument(
        "--bench-imgsz",
        type=int,
        default=None,
        help="use the bench rows at this input size (default: first per model)",
    )
    parser.add_argument(
        "--stage",
        choices=("test", "val"),
        default="test",
        help="which split's metrics to show (default test)",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="write the Markdown table here (default: stdout)"
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the rows as JSON")
    args = parser.parse_args(argv)
    if not args.runs and args.bench is None:
        parser.error("give run folders, --bench, or both")
    metrics = tables.seed_summaries(args.runs, ROWS, "table4_baselines", paper_tag="seed002")
    text, records = table_text(metrics, tables.bench_rows(args.bench, args.bench_imgsz), args.stage)
    tables.emit_table(text, records, args.out, args.json, [label for name, label in ROWS if name not in metrics])
    return 0


if __name__ == "__main__":
    sys.exit(main())
