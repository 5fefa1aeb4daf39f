"""``vloc-data validate PATH``: check a dataset and list every problem with file and line.

PATH may be a pairs CSV, a YOLO or segmentation dataset YAML, a COCO JSON, a VOC
annotation folder (or one .xml), or a folder holding any of these (a generated dataset
folder, for instance). Exit status: 0 when there is no error (warnings allowed), 1 when
the dataset has errors, 2 when PATH cannot be read at all.

Examples:
  vloc-data validate datasets/pairs_small
  vloc-data validate datasets/markers/dataset.yaml --json report.json
  vloc-data validate annotations/instances.json --images images/
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vloc_runtime.formats import atomic_write_text

from vloc_train.data.validate import validate


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__.split("\n\n", 1)[1]
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("path", type=Path, help="dataset file or folder")
    parser.add_argument(
        "--images",
        type=Path,
        action="append",
        default=[],
        help="extra folder to look for COCO/VOC images in (repeatable)",
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the report as JSON to this file")
    parser.add_argument(
        "--max-lines",
        type=int,
        default=None,
        help="print at most this many problems (all are counted and written to --json)",
    )
    parser.add_argument("--strict", action="store_true", help="treat warnings as errors")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--no-cache",
        action="store_true",
        help="decode every image even if .vloc_validate_cache.json says it was good and unchanged",
    )


def run(args: argparse.Namespace) -> int:
    if not args.path.exists():
        raise FileNotFoundError(f"{args.path}: no such file or folder")
    report = validate(args.path, progress=not args.quiet, image_dirs=args.images, cache=not args.no_cache)
    print(report.format_report(args.max_lines))
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(report.to_dict(), indent=2) + "\n")
    failed = not report.ok or (args.strict and report.warnings)
    return 1 if failed else 0
