"""``vloc-runtime segment``: semantic masks (and boxes) from an exported segmentation model.

For every image of ``--images`` (sorted by file name) writes, under ``--out``:

- ``masks/<stem>.png``: single-channel class ids at the image's resolution (score them with
  ``vloc-metrics segmentation --gt GT_MASKS --pred OUT/masks --classes dataset.yaml``);
- ``colour/<stem>.png``: the mask in the model's palette (``--overlay`` blends it over the image);
- ``boxes.json`` (multi-task / detection models): per image a list of
  ``{box: [x1, y1, x2, y2], score, class_id, class_name}`` in original pixels, after
  Gaussian soft-NMS (sigma 0.5, as in seed 003) unless ``--nms standard``.

Example::

    vloc-runtime segment --model yolov5s_psp.onnx --images datasets/segmentation_small/images/test --out seg_out
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from vloc_runtime.formats import FormatError, atomic_write_bytes, atomic_write_text
from vloc_runtime.images import list_images
from vloc_runtime.progress import progress
from vloc_runtime.subcommands import CommandError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__.split("\n\n", 1)[0].split(": ", 1)[1]
    parser.add_argument("--model", required=True, type=Path, help="exported segmentation ONNX file (vloc_task = segment)")
    parser.add_argument("--images", required=True, type=Path, help="folder of images (sorted by file name)")
    parser.add_argument("--out", required=True, type=Path, help="output folder (masks/, colour/, boxes.json)")
    parser.add_argument("--overlay", action="store_true", help="blend the colour mask over the image in colour/")
    parser.add_argument("--conf", type=float, default=None, help="box score threshold (default: the model's metadata)")
    parser.add_argument("--iou", type=float, default=None, help="standard-NMS IoU threshold (default: the model's metadata)")
    parser.add_argument("--nms", choices=("soft", "standard"), default=None, help="box suppression (default: the model's metadata, soft)")


def _png(image: np.ndarray, path: Path) -> None:
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise CommandError(f"{path}: could not encode PNG")
    atomic_write_bytes(path, encoded.tobytes())


def run(args: argparse.Namespace) -> int:
    from vloc_runtime.segmentation import Segmenter

    images = list_images(args.images)
    segmenter = Segmenter(args.model, conf_threshold=args.conf, iou_threshold=args.iou,
                          soft_nms=None if args.nms is None else args.nms == "soft")
    masks_dir, colour_dir = args.out / "masks", args.out / "colour"
    masks_dir.mkdir(parents=True, exist_ok=True)
    colour_dir.mkdir(parents=True, exist_ok=True)
    boxes: dict[str, list[dict]] = {}
    for path in progress(images, "segmenting"):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise FormatError(path, "cannot decode image")
        result = segmenter(image)
        if segmenter.seg_output is not None:
            _png(result.class_ids, masks_dir / f"{path.stem}.png")
            colour = cv2.addWeighted(image, 0.5, result.colour, 0.5, 0.0) if args.overlay else result.colour
            _png(colour, colour_dir / f"{path.stem}.png")
        if segmenter.det_output is not None:
            names = segmenter.box_names
            boxes[path.name] = [
                {"box": [round(float(v), 2) for v in row[:4]], "score": round(float(row[4]), 5), "class_id": int(row[5]),
                 "class_name": names[int(row[5])] if int(row[5]) < len(names) else str(int(row[5]))}
                for row in result.boxes
            ]
    if segmenter.det_output is not None:
        atomic_write_text(args.out / "boxes.json", json.dumps(boxes, indent=1))
    print(f"segmented {len(images)} images -> {args.out}")
    return 0
