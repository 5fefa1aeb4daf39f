"""``vloc-data show PATH --out sheet.png``: contact sheet of random samples with labels drawn.

Boxes with class names and numbered keypoints for detection sets, masks blended over
the image for segmentation sets, both images and a same/different bar for pairs.

Examples:
  vloc-data show datasets/markers --out docs/markers.png --count 12 --split train
  vloc-data show datasets/pairs_small/train.csv --out pairs.png --tile 320x160
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vloc_runtime.subcommands import CommandError

from vloc_train.data.show import write_contact_sheet


def _tile(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 256x192, got {text!r}") from None
    if width < 32 or height < 32:
        raise argparse.ArgumentTypeError("tiles must be at least 32x32 pixels")
    return width, height


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__.split("\n\n", 1)[1]
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument(
        "path", type=Path, help="dataset file or folder (anything vloc-data validate accepts)"
    )
    parser.add_argument("--out", type=Path, required=True, help="PNG file to write")
    parser.add_argument("--count", type=int, default=16, help="number of samples (default 16)")
    parser.add_argument("--columns", type=int, default=4, help="samples per row (default 4)")
    parser.add_argument(
        "--tile", type=_tile, default=(256, 192), help="tile size WIDTHxHEIGHT (default 256x192)"
    )
    parser.add_argument("--split", default=None, help="draw from this split only (default: all)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sample choice")
    parser.add_argument(
        "--images", type=Path, action="append", default=[], help="extra folder to look for COCO/VOC images in"
    )


def run(args: argparse.Namespace) -> int:
    if not args.path.exists():
        raise FileNotFoundError(f"{args.path}: no such file or folder")
    if args.count < 1:
        raise CommandError("--count must be at least 1")
    try:
        out = write_contact_sheet(
            args.path, args.out, args.count, args.columns, args.tile, args.seed, args.split, args.images
        )
    except ValueError as error:
        raise CommandError(str(error)) from None
    print(f"wrote {out}")
    return 0
