"""``vloc-metrics segmentation``: score class-id PNG masks against ground-truth masks.

Masks are matched by file stem (``gt/0001.png`` with ``pred/0001.png``). The class list is
a dataset YAML (``names`` and optional ``ignore_index``) or a text file with one class per
line (an optional leading id, as in CamVid's ``classes.txt``; ``#`` starts a comment).

Example (CamVid, void = 11)::

    vloc-metrics segmentation --gt labels/ --pred predicted/ --classes classes.txt --ignore-index 11
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import yaml
from vloc_runtime.formats import FormatError
from vloc_runtime.subcommands import CommandError

from vloc_train.metrics.segmentation import SegmentationScores

MASK_SUFFIXES = (".png", ".tif", ".tiff", ".bmp")


def read_class_list(path: Path) -> tuple[list[str], int | None]:
    """Class names and the ignore index declared in the file (None when it declares none)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"class list {path} does not exist")
    if path.suffix.lower() in (".yaml", ".yml"):
        data = yaml.safe_load(path.read_text()) or {}
        names = data.get("names") if isinstance(data, dict) else None
        if isinstance(names, dict):
            names = [names[key] for key in sorted(names, key=int)]
        if not isinstance(names, list) or not names:
            raise FormatError(path, "expected a 'names' list (or id: name mapping) of class names")
        ignore = data.get("ignore_index")
        return [str(name) for name in names], (int(ignore) if ignore is not None else None)
    names: list[str] = []
    for line_number, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        first, _, rest = line.partition(" ")
        if first.isdigit() and rest.strip():
            if int(first) != len(names):
                raise FormatError(path, f"class id {first} out of order; expected {len(names)}", line_number)
            line = rest.strip()
        names.append(line)
    if not names:
        raise FormatError(path, "no class names found (one per line expected)")
    return names, None


def read_mask_png(path: Path) -> np.ndarray:
    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise FormatError(path, "not a readable image")
    if mask.ndim != 2:
        raise FormatError(path, f"expected a single-channel mask of class ids, got {mask.shape[2]} channels")
    return mask


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__.split("\n\n", 1)[0].split(": ", 1)[1]
    parser.epilog = "Prints JSON: miou, pixel_acc, iou_per_class (null = class absent from gt and prediction), num_images."
    parser.add_argument("--gt", type=Path, required=True, help="folder of ground-truth class-id PNGs")
    parser.add_argument("--pred", type=Path, required=True, help="folder of predicted class-id PNGs (same file stems)")
    parser.add_argument("--classes", type=Path, required=True, help="dataset YAML with 'names' or a text file, one class per line")
    parser.add_argument("--ignore-index", type=int, default=None,
                        help="ground-truth value to ignore (default: the YAML's ignore_index, else 255)")


def run(args: argparse.Namespace) -> dict:
    names, declared_ignore = read_class_list(args.classes)
    ignore_index = args.ignore_index if args.ignore_index is not None else (declared_ignore if declared_ignore is not None else 255)
    for folder, role in ((args.gt, "--gt"), (args.pred, "--pred")):
        if not Path(folder).is_dir():
            raise CommandError(f"{role} folder {folder} does not exist")
    gt_files = sorted(p for p in Path(args.gt).iterdir() if p.suffix.lower() in MASK_SUFFIXES)
    if not gt_files:
        raise CommandError(f"no mask images ({', '.join(MASK_SUFFIXES)}) in {args.gt}")
    predictions = {p.stem: p for p in Path(args.pred).iterdir() if p.suffix.lower() in MASK_SUFFIXES}
    scores = SegmentationScores(len(names), ignore_index, names)
    for gt_path in gt_files:
        pred_path = predictions.get(gt_path.stem)
        if pred_path is None:
            raise CommandError(f"no prediction for {gt_path.name} in {args.pred}")
        target, prediction = read_mask_png(gt_path), read_mask_png(pred_path)
        if target.shape != prediction.shape:
            raise FormatError(pred_path, f"mask is {prediction.shape[1]}x{prediction.shape[0]} but ground truth "
                                         f"{gt_path.name} is {target.shape[1]}x{target.shape[0]}")
        try:
            scores.update(prediction, target)
        except ValueError as error:
            raise FormatError(pred_path, f"{error} (pair {gt_path.name}); classes from {args.classes}") from None
    result = scores.compute()
    result["num_images"] = len(gt_files)
    result["ignore_index"] = ignore_index
    return result
