#!/usr/bin/env python
"""Gather the Siamese study (seed 000, Table I) into one Markdown table, the paper beside ours.

Reads every ``metrics.json`` under the given folders (a ``vloc-train -m`` multirun folder,
run folders, or the files themselves). Rows are matched by experiment name
(``siamese_resnet`` and ``siamese_resnet_cpu`` are both the Siamese ResNet row); a row that
ran with several seeds shows mean ± std over them and n, and the notes under the table name
the rows whose difference is within that spread. Our figures are test-set figures at the
threshold chosen on validation (the paper reports its validation split; pass
``--stage val`` for those).

    vloc-train -m experiment=siamese_yolov5,siamese_resnet,siamese_alexnet,siamese_googlenet seed=1,2,3
    python scripts/table1_siamese.py multirun/2026-12-14/ --out table1.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vloc_train.report.table1_siamese import PAPER, ROWS, build_table  # noqa: F401  (the table lives in the library)
from vloc_train.run import tables


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("paths", nargs="+", type=Path, help="multirun folders, run folders or metrics.json files")
    parser.add_argument("--stage", choices=("val", "test"), default="test", help="which split's metrics to show (default test)")
    parser.add_argument("--out", type=Path, default=None, help="write the Markdown here as well as to stdout")
    args = parser.parse_args(argv)
    runs = tables.seed_summaries(args.paths, ROWS, "table1_siamese", paper_tag="seed000")
    if not runs:
        print("table1_siamese: error: no Siamese Table I runs (siamese_yolov5/resnet/alexnet/googlenet) found", file=sys.stderr)
        return 2
    table = build_table(runs, args.stage)
    print(table)
    if args.out:
        args.out.write_text(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
