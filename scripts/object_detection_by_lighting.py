"""Detection recall and precision of the library's static objects, per visit lighting and per class (issue 12).

The object-loop rule needs the same objects found on every visit of a place, so this splits a
detector's hits on one split of the objects set by the visit's lighting (``map`` = visit 0, ``same``,
``changed`` and its weather) and by class: a detection of a static class at or above the confidence
threshold is a hit when it takes a same-class label box at IoU >= 0.5 (greedy by score,
``vloc_runtime.detection.match_by_score``). Writes JSON (``--out``) and prints a table.

    python scripts/object_detection_by_lighting.py --dataset datasets/objects_small --split test \\
        --detector outputs/detect/objects_yolov8n_cpu/<run>/objects_yolov8n_cpu.onnx --out outputs/object_loops/detection_by_lighting.json
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import yaml
from vloc_runtime import object_loop_pipeline as P
from vloc_runtime.detection import Detector, box_iou, match_by_score
from vloc_runtime.formats import atomic_write_text
from vloc_runtime.model import load_onnx
from vloc_runtime.semantic_library import read_library


def _hits(found, truth, name: str, library, threshold: float) -> tuple[int, int, int]:
    """(hits, label boxes, detections) of one class in one frame."""
    keep = [i for i, n in enumerate(found.class_names) if library.canonical(n) == name and found.scores[i] >= threshold]
    labels = [j for j, n in enumerate(truth.class_names) if library.canonical(n) == name]
    if not keep:
        return 0, len(labels), 0
    ious = box_iou(found.boxes[keep], truth.boxes[labels]) if labels else np.zeros((len(keep), 0))
    matches = match_by_score(ious, found.scores[keep], np.zeros(len(keep)), np.zeros(len(labels)), 0.5)
    return sum(column >= 0 for _, column, _ in matches), len(labels), len(keep)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, default=Path("datasets/objects_small"))
    parser.add_argument("--split", default="test")
    parser.add_argument("--detector", type=Path, required=True)
    parser.add_argument("--library", type=Path, default=None, help="library YAML (default: the detector's metadata)")
    parser.add_argument("--thresholds", type=float, nargs="+", default=[0.25, 0.5])
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    detector = Detector(load_onnx(args.detector, "detect"))
    library = read_library(args.library) if args.library else P.library_of_model(detector.model)
    detector.conf_threshold = min(args.thresholds)
    names = list(yaml.safe_load((args.dataset / "dataset.yaml").read_text())["names"])
    with (args.dataset / "visits.csv").open(newline="") as handle:
        visits = sorted((row for row in csv.DictReader(handle) if row["split"] == args.split), key=lambda r: r["image"])
    if not visits:
        raise SystemExit(f"{args.dataset}/visits.csv: no frame of split {args.split!r}")
    counts: dict[str, list[int]] = {}
    for row in visits:
        path = args.dataset / row["image"]
        image = cv2.imread(str(path))
        if image is None:
            raise SystemExit(f"{path}: not an image")
        height, width = image.shape[:2]
        truth = P.read_label_objects(args.dataset / "labels" / args.split / (path.stem + ".txt"), names, width, height)
        found = P.detected_objects(detector(image))
        lighting = row["lighting"]
        for threshold in args.thresholds:
            for name in library.static:
                hits = _hits(found, truth, name, library, threshold)
                for key in (f"{threshold:g}/lighting/{lighting}", f"{threshold:g}/class/{name}/{lighting}",
                            *([f"{threshold:g}/lighting/changed {row['weather']}"] if lighting == "changed" else [])):
                    total = counts.setdefault(key, [0, 0, 0])
                    for index, value in enumerate(hits):
                        total[index] += value
    results = {key: {"hits": h, "labels": n, "detections": d, "recall": round(h / n, 4) if n else None,
                     "precision": round(h / d, 4) if d else None} for key, (h, n, d) in sorted(counts.items())}
    for key, value in results.items():
        if "/lighting/" in key:
            print(f"{key:32s} recall {value['recall']}  precision {value['precision']}  "
                  f"({value['hits']} of {value['labels']} labels, {value['detections']} detections)", file=sys.stderr)
    record = {"dataset": str(args.dataset), "split": args.split, "detector": str(args.detector),
              "library": library.name, "iou": 0.5, "frames": len(visits), "results": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(record, indent=2) + "\n")
    print(f"-> {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
