"""``vloc-data stats PATH``: class counts, box-size histogram, mask class shares, pair balance.

PATH is anything ``vloc-data validate`` accepts. Prints rich tables; ``--json FILE``
also writes every number.

Examples:
  vloc-data stats datasets/markers
  vloc-data stats datasets/pairs_small --json pairs_stats.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vloc_runtime.formats import atomic_write_text

from vloc_train.data.stats import dataset_stats, print_stats


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__.split("\n\n", 1)[1]
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("path", type=Path, help="dataset file or folder")
    parser.add_argument("--json", type=Path, default=None, help="write the statistics as JSON to this file")
    parser.add_argument(
        "--images", type=Path, action="append", default=[], help="extra folder to look for COCO/VOC images in"
    )


def run(args: argparse.Namespace) -> int:
    if not args.path.exists():
        raise FileNotFoundError(f"{args.path}: no such file or folder")
    results = dataset_stats(args.path, args.images)
    print_stats(results)
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
