"""``vloc-metrics detection``: score COCO-format detections (from any detector) against COCO ground truth.

Ground truth is a COCO JSON (``images``, ``annotations``, ``categories``); predictions a
COCO results list (``image_id``, ``category_id``, ``bbox`` [x, y, w, h] in pixels,
``score``), as written by ``vloc-runtime detect``. Prints precision, recall, map50,
map50_95 and a per-class table as JSON.

Example::

    vloc-metrics detection --gt datasets/markers/coco_test.json --pred preds.json --plots plots/
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from vloc_runtime.formats import FormatError

from vloc_train.metrics.detection import ImageBoxes, evaluate_detections, save_detection_plots


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--gt", required=True, type=Path, help="COCO ground-truth JSON (images, annotations, categories)")
    parser.add_argument("--pred", required=True, type=Path, help="COCO results JSON: list of {image_id, category_id, bbox, score}")
    parser.add_argument("--max-detections", type=int, default=100, help="per image and class, as COCO (default 100)")
    parser.add_argument("--plots", type=Path, default=None, help="also write PR / F1 curves and the confusion matrix here")


def _load_json(path: Path):
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise FormatError(path, f"not valid JSON: {error.msg}", error.lineno) from None


def _xywh_to_xyxy(bbox, path: Path, what: str) -> list[float]:
    if not isinstance(bbox, list) or len(bbox) != 4:
        raise FormatError(path, f"{what}: 'bbox' must be [x, y, w, h], got {bbox!r}")
    x, y, w, h = (float(v) for v in bbox)
    return [x, y, x + w, y + h]


def load_coco_pair(gt_path: Path, pred_path: Path) -> tuple[list[ImageBoxes], list[ImageBoxes], list[str]]:
    """Aligned ground truth and predictions per image (sorted by image id) and the class names."""
    gt = _load_json(gt_path)
    if not isinstance(gt, dict) or not all(key in gt for key in ("images", "annotations", "categories")):
        raise FormatError(gt_path, "expected a COCO object with 'images', 'annotations' and 'categories'")
    categories = sorted(gt["categories"], key=lambda c: c["id"])
    class_index = {c["id"]: i for i, c in enumerate(categories)}
    image_ids = sorted(image["id"] for image in gt["images"])
    gt_rows: dict = {image_id: ([], []) for image_id in image_ids}
    for number, annotation in enumerate(gt["annotations"]):
        what = f"annotation #{number}"
        if annotation.get("iscrowd", 0):
            raise FormatError(gt_path, f"{what}: crowd annotations are not supported")
        if annotation["image_id"] not in gt_rows or annotation["category_id"] not in class_index:
            raise FormatError(gt_path, f"{what}: unknown image_id {annotation['image_id']} or category_id {annotation['category_id']}")
        gt_rows[annotation["image_id"]][0].append(_xywh_to_xyxy(annotation["bbox"], gt_path, what))
        gt_rows[annotation["image_id"]][1].append(class_index[annotation["category_id"]])
    predictions = _load_json(pred_path)
    if isinstance(predictions, dict) and "annotations" in predictions:
        predictions = predictions["annotations"]
    if not isinstance(predictions, list):
        raise FormatError(pred_path, "expected a list of COCO results {image_id, category_id, bbox, score}")
    pred_rows: dict = {image_id: ([], [], []) for image_id in image_ids}
    for number, prediction in enumerate(predictions):
        what = f"result #{number}"
        try:
            image_id, category_id, score = prediction["image_id"], prediction["category_id"], float(prediction["score"])
        except (KeyError, TypeError, ValueError):
            raise FormatError(pred_path, f"{what}: needs image_id, category_id, bbox and a numeric score") from None
        if image_id not in pred_rows:
            raise FormatError(pred_path, f"{what}: image_id {image_id} is not in the ground truth")
        if category_id not in class_index:
            raise FormatError(pred_path, f"{what}: category_id {category_id} is not in the ground truth's categories")
        pred_rows[image_id][0].append(_xywh_to_xyxy(prediction.get("bbox"), pred_path, what))
        pred_rows[image_id][1].append(class_index[category_id])
        pred_rows[image_id][2].append(score)
    ground_truth = [ImageBoxes(np.array(gt_rows[i][0]).reshape(-1, 4), gt_rows[i][1]) for i in image_ids]
    predicted = [ImageBoxes(np.array(pred_rows[i][0]).reshape(-1, 4), pred_rows[i][1], pred_rows[i][2]) for i in image_ids]
    return ground_truth, predicted, [str(c["name"]) for c in categories]


def run(args: argparse.Namespace) -> dict:
    ground_truth, predictions, names = load_coco_pair(args.gt, args.pred)
    result = evaluate_detections(ground_truth, predictions, names, max_detections=args.max_detections)
    if args.plots is not None:
        save_detection_plots(result, args.plots)
    return result.as_dict()
