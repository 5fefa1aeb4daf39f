#!/usr/bin/env python
"""The loop-closure table (issue 11): every Siamese run on the synthetic test split and Nordland, beside the floors.

Finds every Siamese training run under the given folders (a ``vloc-train -m`` multirun folder, run
folders or metrics.json files), loads each run's best checkpoint and scores it on every
``--pairs NAME=CSV`` set with the functions of ``vloc-eval pairs=CSV``: ROC AUC, PR AUC and recall at
100 % precision at each method's best threshold on the set, accuracy at the threshold the run's own
validation chose, Recall@1/5/10 of the best match. Rows are experiments, mean ± sample std over
their seeds (one run per seed, the newest); raw pixels, HOG and ORB + RANSAC are scored once per set in
the same run. Writes the Markdown, a JSON of every (run, set) record and a PNG of ROC AUC and R@1.

    vloc-data convert nordland ../shared/data/nordland_tiny_64x32 --out datasets/nordland_pairs --split 0.7,0.1,0.2 --sequential
    vloc-train -m experiment=quickstart,siamese_yolov5_cpu,siamese_nordland_ms_cpu,siamese_synthetic_ms_cpu seed=1,2,3
    python scripts/table_loop_closure.py multirun/<date>/<time> \\
        --pairs synthetic=datasets/pairs_small/test.csv --pairs nordland=datasets/nordland_pairs/test.csv \\
        --out docs/reports/loop_closure.md
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from vloc_runtime.formats import FormatError, atomic_write_text
from vloc_runtime.progress import Progress

from vloc_train.eval.files import FileEvalSettings
from vloc_train.report import loop_closure


def main(argv: list[str] | None = None) -> int:
    summary, _, usage = __doc__.partition("\n\n")
    parser = argparse.ArgumentParser(description=summary, epilog=usage, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="multirun / run folders or metrics.json files of Siamese training runs")
    parser.add_argument("--pairs", action="append", default=[], metavar="NAME=CSV", help="a pair set to score on (repeat); image_a,image_b,label")
    parser.add_argument("--baselines", nargs="*", default=list(FileEvalSettings.baselines), help="floors to score (default: raw_pixels hog orb_ransac)")
    parser.add_argument("--out", type=Path, default=None, help="Markdown file (default: print); the JSON and PNG go beside it")
    args = parser.parse_args(argv)
    try:
        pair_sets = loop_closure.parse_pair_sets(args.pairs)
    except (ValueError, FormatError) as error:
        print(f"table_loop_closure: error: {error}", file=sys.stderr)
        return 2
    try:
        rows = loop_closure.siamese_rows(args.runs)
    except SystemExit as error:  # tables.gather_runs names the missing path or the file that is not JSON
        print(error, file=sys.stderr)
        return 2
    if not rows:
        print(f"table_loop_closure: error: no Siamese training run (metrics.json with task siamese) under {', '.join(map(str, args.runs))}", file=sys.stderr)
        return 2
    settings = FileEvalSettings(baselines=tuple(args.baselines))
    total = len(pair_sets) * (sum(row.n for row in rows.values()) + 1)
    with Progress() as progress:
        progress.start(total, "scoring")
        try:
            scored = loop_closure.score_rows(rows, pair_sets, settings, on_run=lambda _: progress.advance(1))
        except (ValueError, FileNotFoundError, FormatError) as error:
            print(f"table_loop_closure: error: {error}", file=sys.stderr)
            return 2
    table = loop_closure.build_table(scored, pair_sets, settings.baselines)
    if args.out is None:
        print(table)
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, table)
    json_path = args.out.with_suffix(".json")
    atomic_write_text(json_path, json.dumps(loop_closure.records_json(scored), indent=2) + "\n")
    figure = loop_closure.plot(scored, pair_sets, settings.baselines, args.out.with_suffix(".png"))
    print(table)
    print(f"wrote {args.out}, {json_path}, {figure}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
