"""``vloc-report PATH [PATH ...]``: every paper table the runs allow, on one Markdown + HTML page.

Searches the folders given (``multirun/<date>/<time>/`` sweeps, ``outputs/``, single run
folders, or metrics.json / table JSON files) for:

  training runs   metrics.json of vloc-train  ->  Table I (seed 000, Siamese backbones),
                                                 Tables 4 and 6 (seed 002, detection baselines and
                                                 the Lightv8n ablation), Table II (seed 003, segmentation)
  system outputs  table3.json                 ->  Table III (seed 000, localisation drift)
                  object_loops.json           ->  object-level loop closure (seed 001)
                  table.json (per-axis errors) -> Tables 8-9 (seed 002, positioning)
                  metrics.json + report.md    ->  semantic map (seed 003)
  costs           bench.json of vloc-bench    ->  FPS and size columns of Tables 4 and 6

and writes OUT/report.md (figures in OUT/figures/) and OUT/report.html (self-contained, figures
embedded). Each table has the paper's numbers beside ours; a row that ran with several seeds
shows mean +- std and n. Under each table: every run behind it with its command, config hash,
git commit, machine, torch thread count, CPU and wall seconds; its training curves (CSV or
TensorBoard logs) and PR curves. A table without runs is listed as "not in these runs" with the
command that makes it. Debug runs (debug=fdr ...) and vloc-eval folders are listed, never rows.

Examples:

  vloc-report outputs/                                      everything trained and evaluated here
  vloc-report multirun/2026-12-17/08-00-00/ --out outputs/report/table6
  vloc-report multirun/2026-12-17/ outputs/table3 outputs/object_loops --bench outputs/bench/<time>/bench.json --bench-imgsz 320
  vloc-report outputs/ --stage val                          validation-split figures instead of test

Exit status 0 with the two paths printed; 2 with a one-line reason for a path that does not
exist or holds no runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vloc_train.report.build import SCRIPT, build_report
from vloc_train.report.collect import ReportInputError, collect


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=SCRIPT, description=__doc__.split("\n\n", 1)[0].replace("``", ""), epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    parser.add_argument("paths", nargs="+", type=Path, metavar="PATH",
                        help="multirun / outputs / run folders, or metrics.json, table3.json, object_loops.json, table.json files")  # fmt: skip
    parser.add_argument("--out", type=Path, default=Path("outputs/report"),
                        help="folder for report.md, report.html and figures/ (default: outputs/report)")  # fmt: skip
    parser.add_argument("--stage", choices=("test", "val"), default="test", help="which split's metrics the tables show (default test)")
    parser.add_argument("--bench", type=Path, default=None,
                        help="bench.json of vloc-bench for the cost columns (default: the newest bench.json under the paths)")  # fmt: skip
    parser.add_argument("--bench-imgsz", type=int, default=None, help="use the bench rows at this input size (default: first per model)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.bench is not None and not args.bench.is_file():
            raise ReportInputError(f"--bench {args.bench}: no such file")
        found = collect(args.paths)
        page = build_report(found, args.paths, args.stage, args.bench, args.bench_imgsz)
    except ReportInputError as error:
        print(f"{SCRIPT}: error: {error}", file=sys.stderr)
        return 2
    except SystemExit as error:  # the table helpers stop with a one-line message (e.g. a metrics.json that is not JSON)
        if isinstance(error.code, str):
            print(error.code, file=sys.stderr)
            return 2
        raise
    markdown, html = page.write(args.out)
    print(f"report: {markdown}\n        {html}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
