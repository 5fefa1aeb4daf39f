"""``vloc-data convert KIND SOURCE --out DIR``: convert between formats and import real sets.

Kinds:
  yolo-voc   YOLO dataset YAML -> VOC XML per image (DIR/<split>/*.xml, DIR/classes.txt)
  voc-yolo   VOC folder -> YOLO set (DIR/images, DIR/labels, DIR/dataset.yaml)
  yolo-coco  YOLO dataset YAML -> COCO JSON per split (DIR/<split>.json)
  coco-yolo  COCO JSON file(s) -> YOLO set
  nordland   Nordland summer/ + winter/ (same file name = same place) -> pairs CSVs
  camvid     CamVid images/ + labels/ (11 classes, 11 = void) -> segmentation set
  dota       DOTA images/ + labelTxt/ (oriented boxes) -> YOLO or COCO (axis-aligned)
  objects-pairs  a `vloc-data generate objects` set's loop truth -> pairs CSVs per split (Siamese training)

Examples:
  vloc-data convert yolo-coco datasets/markers/dataset.yaml --out datasets/markers/coco
  vloc-data convert nordland ../shared/data/nordland_tiny_64x32 --out datasets/nordland --split 0.8
  vloc-data convert camvid ../shared/data/camvid_segnet_val --out datasets/camvid --test-fraction 0.2
  vloc-data convert dota ../shared/data/aerial_boxes_dota_sahi/dota --out datasets/dota --to coco
  vloc-data convert objects-pairs datasets/objects_small --out datasets/objects_pairs

Each output is validated afterwards (skip with --no-validate).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vloc_runtime.subcommands import CommandError

from vloc_train.data import convert
from vloc_train.data.object_pairs import object_loops_to_pairs

KINDS = ("yolo-voc", "voc-yolo", "yolo-coco", "coco-yolo", "nordland", "camvid", "dota", "objects-pairs")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__.split("\n\n", 1)[1]
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("kind", choices=KINDS, help="what to convert (see above)")
    parser.add_argument("source", type=Path, nargs="+", help="input dataset YAML, folder or JSON file(s)")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    group = parser.add_argument_group("YOLO / VOC / COCO")
    group.add_argument(
        "--images",
        type=Path,
        action="append",
        default=[],
        help="folder to look for VOC/COCO images in (repeatable)",
    )
    group.add_argument(
        "--names", default=None, help="class names, comma-separated (voc-yolo, dota); default from the data"
    )
    group.add_argument("--split", default=None, help="coco-yolo: split for files not named train/val/test (default train); "
                       "nordland: train fraction (e.g. 0.8; val and test share the rest) or train,val,test fractions")  # fmt: skip
    group.add_argument(
        "--link", action="store_true", help="hard-link images instead of copying them (same filesystem)"
    )
    group = parser.add_argument_group("importers")
    group.add_argument(
        "--min-gap",
        type=int,
        default=50,
        help="nordland: places (sorted file-name index) between the two images of a negative (default 50)",
    )
    group.add_argument(
        "--hard-fraction",
        type=float,
        default=0.25,
        help="nordland: share of negatives just past --min-gap (default 0.25)",
    )
    group.add_argument(
        "--block",
        type=int,
        default=None,
        help="places / frames per contiguous split block (nordland 100, camvid 10)",
    )
    group.add_argument("--max-places", type=int, default=None, help="nordland: use only the first N places")
    group.add_argument(
        "--sequential",
        action="store_true",
        help="nordland: consecutive splits along the track (train first, test last) instead of shuffled blocks",
    )
    group.add_argument(
        "--copy-images",
        action="store_true",
        help="nordland: copy images under DIR/images instead of referencing them",
    )
    group.add_argument(
        "--test-fraction", type=float, default=0.0, help="camvid: share of frames for the test split"
    )
    group.add_argument(
        "--val-fraction", type=float, default=0.0, help="camvid: share of frames for the val split"
    )
    group.add_argument(
        "--ignore-index", type=int, default=255, help="camvid: mask value for void pixels (default 255)"
    )
    group.add_argument(
        "--to", choices=("yolo", "coco"), default="yolo", help="dota: output format (default yolo)"
    )
    group.add_argument("--skip-difficult", action="store_true", help="dota: drop objects marked difficult")
    group.add_argument("--negatives-per-positive", type=int, default=1,
                       help="objects-pairs: non-overlapping frames paired with each loop pair's first frame (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the deterministic splits and negatives")
    parser.add_argument("--no-validate", action="store_true", help="do not validate the output")


def _single(args: argparse.Namespace) -> Path:
    if len(args.source) != 1:
        raise CommandError(f"{args.kind} takes one source, got {len(args.source)}")
    if not args.source[0].exists():
        raise FileNotFoundError(f"{args.source[0]}: no such file or folder")
    return args.source[0]


def run(args: argparse.Namespace) -> int:
    names = [n.strip() for n in args.names.split(",")] if args.names else None
    try:
        if args.kind == "yolo-voc":
            summary = convert.yolo_to_voc(_single(args), args.out)
        elif args.kind == "voc-yolo":
            summary = convert.voc_to_yolo(
                _single(args), args.out, names, args.images, copy_images=not args.link
            )
        elif args.kind == "yolo-coco":
            summary = convert.yolo_to_coco(_single(args), args.out)
        elif args.kind == "coco-yolo":
            summary = convert.coco_to_yolo(
                args.source, args.out, args.split, args.images, copy_images=not args.link
            )
        elif args.kind == "nordland":
            summary = convert.nordland_to_pairs(
                _single(args), args.out, args.split, args.min_gap, args.hard_fraction, args.block or 100,
                args.seed, args.max_places, args.copy_images, not args.sequential,
            )  # fmt: skip
        elif args.kind == "camvid":
            summary = convert.camvid_to_segmentation(
                _single(args),
                args.out,
                args.test_fraction,
                args.val_fraction,
                args.ignore_index,
                args.block or 10,
                args.seed,
            )
        elif args.kind == "objects-pairs":
            summary = object_loops_to_pairs(_single(args), args.out, args.negatives_per_positive, args.seed)
        else:
            summary = convert.dota_to_detection(_single(args), args.out, args.to, names, args.skip_difficult)
    except ValueError as error:
        if isinstance(error, convert.FormatError):
            raise
        raise CommandError(str(error)) from None
    print(summary)
    if args.no_validate:
        return 0
    from vloc_train.data.validate import validate

    report = validate(args.out, image_dirs=args.images)
    print(report.format_report(max_lines=20))
    return 0 if report.ok else 1
