"""``vloc-runtime detect``: run an exported detector over a folder of images; COCO-format predictions.

Images are taken in sorted file-name order. Each prediction is a COCO result
``{image_id, category_id, bbox: [x, y, w, h], score, file_name}`` in original pixels.
By default image ids count from 1 in that order and category id = class index + 1, the
convention of ``vloc-data convert`` (YOLO -> COCO), so the file scores directly with
``vloc-metrics detection``. ``--gt COCO.json`` takes image and category ids from a
ground-truth file instead (images matched by file name).

Examples::

    vloc-runtime detect --model lightv8n.onnx --images datasets/markers/images/test --out preds.json
    vloc-runtime detect --model m.onnx --images frames/ --draw drawn/ --conf 0.4 --soft-nms
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2

from vloc_runtime.formats import FormatError, atomic_write_text
from vloc_runtime.images import list_images
from vloc_runtime.progress import progress
from vloc_runtime.subcommands import CommandError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, type=Path, help="exported detection ONNX file (vloc_task = detect)")
    parser.add_argument("--images", required=True, type=Path, help="folder of images (sorted by file name)")
    parser.add_argument("--out", type=Path, default=None, help="write the COCO results JSON here (default: stdout)")
    parser.add_argument("--draw", type=Path, default=None, help="also write each image with its boxes drawn into this folder")
    parser.add_argument("--gt", type=Path, default=None, help="COCO ground truth whose image / category ids to use")
    parser.add_argument("--conf", type=float, default=None, help="score threshold (default: the model's metadata, usually 0.25)")
    parser.add_argument("--iou", type=float, default=None, help="NMS IoU threshold (default: the model's metadata, 0.7)")
    parser.add_argument("--soft-nms", action="store_true", help="Gaussian soft-NMS (sigma from metadata, 0.5) instead of NMS")


def _ids_from_gt(path: Path, names: list[str]) -> tuple[dict[str, int], dict[int, int]]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CommandError(f"{path}: ground-truth file not found") from None
    except json.JSONDecodeError as error:
        raise FormatError(path, f"not valid JSON: {error.msg}", error.lineno) from None
    images = {Path(image["file_name"]).name: int(image["id"]) for image in data.get("images", [])}
    by_name = {str(c["name"]): int(c["id"]) for c in data.get("categories", [])}
    missing = [name for name in names if name not in by_name]
    if missing:
        raise CommandError(f"{path}: categories lack the model's classes {', '.join(missing)}")
    return images, {index: by_name[name] for index, name in enumerate(names)}


def run(args: argparse.Namespace) -> int:
    from vloc_runtime.detection import Detector, draw_detections
    from vloc_runtime.model import load_onnx

    images = list_images(args.images)
    detector = Detector(load_onnx(args.model, "detect"), conf_threshold=args.conf, iou_threshold=args.iou, soft_nms=True if args.soft_nms else None)
    image_ids = {path.name: index for index, path in enumerate(images, start=1)}
    category_ids = {index: index + 1 for index in range(len(detector.names))}
    if args.gt is not None:
        gt_images, category_ids = _ids_from_gt(args.gt, detector.names)
        unknown = [path.name for path in images if path.name not in gt_images]
        if unknown:
            raise CommandError(f"{args.gt}: no image entry for {unknown[0]} (and {len(unknown) - 1} more)")
        image_ids = gt_images
    if args.draw is not None:
        args.draw.mkdir(parents=True, exist_ok=True)
    results = []
    for path in progress(images, "detecting"):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise FormatError(path, "cannot decode image (corrupt or not an image)")
        found = detector(image)
        for box, score, class_id in zip(found.boxes_xyxy, found.scores, found.class_ids):
            x1, y1, x2, y2 = (float(v) for v in box)
            results.append({
                "image_id": image_ids[path.name], "category_id": category_ids[int(class_id)],
                "bbox": [round(x1, 3), round(y1, 3), round(x2 - x1, 3), round(y2 - y1, 3)],
                "score": round(float(score), 5), "file_name": path.name,
            })  # fmt: skip
        if args.draw is not None:
            cv2.imwrite(str(args.draw / f"{path.stem}.png"), draw_detections(image, found))
    text = json.dumps(results, indent=1) + "\n"
    if args.out is None:
        sys.stdout.write(text)
    else:
        atomic_write_text(args.out, text)
        print(f"{len(results)} detections on {len(images)} images -> {args.out}", file=sys.stderr)
    return 0

