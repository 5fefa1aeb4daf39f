"""The object-loop table (seed 001, issue 12): objects (paper rule and extensions), Siamese and fused, measured.

Map = the first visit (visit 0, noon, clear) of the split's places; queries = visit 1 (``same``
lighting: noon, clear) or visits 2+ (``changed``: evening/dusk/overcast, haze/rain), each matched
against every map frame. Truth: ``loop_truth/<split>.csv`` (ground-footprint IoU >= 0.4). Boxes:
``oracle`` (the label files: the matching rule alone) or ``detector`` (the exported detector's
boxes, library filter at its confidence threshold). Dynamic objects: ``with`` (``images/``) or
``without`` (``static/images/``, the same frames rendered without movers; test split only).

Per row: precision and recall at the method's threshold (objects 0.8 as the paper, Siamese 0.5 =
the model's distance threshold, fused 0.5), max recall at 100 % precision and PR-AUC
(``vloc_runtime.object_loop_pipeline``). Writes ``<out>/object_loops.json``, ``<out>/object_loops.md``
and PR curves ``<out>/pr_<boxes>_<dynamic>_<lighting>.png``.

    python scripts/object_loop_table.py --dataset datasets/objects_small \\
        --detector outputs/.../objects_yolov8n_cpu.onnx \\
        --siamese outputs/siamese/siamese_yolov5_cpu/2026-12-17_04-12-53/siamese_yolov5_cpu.onnx --out outputs/object_loops
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import yaml
from vloc_runtime import object_loop_pipeline as P
from vloc_runtime.commands.embed import embed_images
from vloc_runtime.detection import Detector
from vloc_runtime.embedding import SiameseEmbedder, embedding_distance
from vloc_runtime.formats import atomic_write_text
from vloc_runtime.model import load_onnx
from vloc_runtime.semantic_library import read_library

OBJECT_VARIANTS = {
    "objects (paper)": (0, False),
    "objects +tolerance 1": (1, False),
    "objects +align": (0, True),
    "objects +tolerance 1 +align": (1, True),
}
OBJECT_THRESHOLD = 0.8
SIAMESE_THRESHOLD = 0.5
FUSED_THRESHOLD = 0.5


def _visits(dataset: Path, split: str) -> list[dict[str, str]]:
    with (dataset / "visits.csv").open(newline="") as handle:
        return [row for row in csv.DictReader(handle) if row["split"] == split]


def _objects(dataset: Path, folder: str, names: list[str], frames: list[str], detector: Detector | None, split: str):
    images = [dataset / folder / "images" / split / name if folder else dataset / "images" / split / name for name in frames]
    if detector is None:
        labels = (dataset / folder / "labels" / split) if folder else (dataset / "labels" / split)
        out = []
        for path in images:
            height, width = cv2.imread(str(path)).shape[:2]
            out.append(P.read_label_objects(labels / (path.stem + ".txt"), names, width, height))
        return out, images
    return [P.detected_objects(detector(cv2.imread(str(path)))) for path in images], images


def _visits_figure(dataset: Path, split: str, names: list[str], library, frames: list[str], path: Path) -> None:
    """One test place over its visits (map, same, changed), label boxes green (static) or red (dynamic)."""
    place = frames[0].split("_", 1)[1]
    panels = []
    for name in sorted(f for f in frames if f.endswith(place)):
        image = cv2.imread(str(dataset / "images" / split / name))
        height, width = image.shape[:2]
        objects = P.read_label_objects(dataset / "labels" / split / (Path(name).stem + ".txt"), names, width, height)
        for box, class_name in zip(objects.boxes.round().astype(int), objects.class_names):
            colour = (40, 220, 40) if library.is_static(class_name) else (40, 40, 230)
            cv2.rectangle(image, tuple(box[:2]), tuple(box[2:]), colour, 2)
            cv2.putText(image, class_name, (int(box[0]), max(int(box[1]) - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1)
        cv2.putText(image, name, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2)
        panels.append(cv2.resize(image, (width // 2, height // 2), interpolation=cv2.INTER_AREA))
    ok, encoded = cv2.imencode(".png", np.hstack(panels))
    if ok:
        temporary = path.with_name(f".{path.name}.tmp")
        temporary.write_bytes(encoded.tobytes())
        temporary.replace(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, default=Path("datasets/objects_small"))
    parser.add_argument("--split", default="test")
    parser.add_argument("--detector", type=Path, required=True, help="exported detector ONNX (carries the library)")
    parser.add_argument("--siamese", type=Path, required=True, help="exported Siamese branch ONNX")
    parser.add_argument("--library", type=Path, default=None, help="library YAML (default: the detector's metadata)")
    parser.add_argument("--object-weight", type=float, default=0.5)
    parser.add_argument("--out", type=Path, default=Path("outputs/object_loops"))
    args = parser.parse_args(argv)
    started = time.perf_counter()
    spec = yaml.safe_load((args.dataset / "dataset.yaml").read_text())
    names = list(spec["names"])
    detector = Detector(load_onnx(args.detector, "detect"))
    library = read_library(args.library) if args.library else P.library_of_model(detector.model)
    detector.conf_threshold = min(detector.conf_threshold, library.lowest_threshold)
    embedder = SiameseEmbedder(args.siamese)
    truth = P.read_loop_truth(args.dataset / "loop_truth" / f"{args.split}.csv")
    visits = sorted(_visits(args.dataset, args.split), key=lambda row: row["image"])
    frames = [Path(row["image"]).name for row in visits]
    visit_of = [int(row["visit"]) for row in visits]
    lighting_of = [row["lighting"] for row in visits]
    map_frames = np.array([i for i, v in enumerate(visit_of) if v == 0])
    rows, curves = [], {}
    for dynamic, folder in (("with", ""), ("without", "static")):
        if folder and not (args.dataset / folder / "images" / args.split).is_dir():
            print(f"no {folder}/images/{args.split}: skipping 'without dynamic objects'", file=sys.stderr)
            continue
        images = [args.dataset / folder / "images" / args.split / f for f in frames]
        embeddings = embed_images(embedder, images, 32, "siamese", False)
        siamese = P.siamese_scores(embeddings, lambda q, k: embedding_distance(q, k, embedder.distance),
                                   embedder.distance_threshold)
        for boxes in ("oracle", "detector"):
            objects, _ = _objects(args.dataset, folder, names, frames, detector if boxes == "detector" else None, args.split)
            places = P.library_objects(objects, library)
            methods = {name: (P.object_scores(places, tol, align), OBJECT_THRESHOLD)
                       for name, (tol, align) in OBJECT_VARIANTS.items()}
            methods["siamese"] = (siamese, SIAMESE_THRESHOLD)
            methods["fused (paper + siamese)"] = (P.fused_scores(methods["objects (paper)"][0], siamese, args.object_weight),
                                                  FUSED_THRESHOLD)
            methods["fused (tolerance 1 + align + siamese)"] = (
                P.fused_scores(methods["objects +tolerance 1 +align"][0], siamese, args.object_weight), FUSED_THRESHOLD)
            for lighting in ("same", "changed"):
                queries = [i for i, name in enumerate(lighting_of) if name == lighting]
                condition_curves = {}
                for method, (score, threshold) in methods.items():
                    best = P.best_matches(queries, lambda q: map_frames, score)
                    scores, right, _, positives = P.judge(
                        best, lambda q, m: truth.is_loop(frames[q], frames[m]),
                        lambda q: any(truth.is_loop(frames[q], frames[j]) for j in map_frames))
                    metrics = P.loop_metrics(scores, right, positives, threshold)
                    _, precision, recall = P.pr_curve(scores, right, positives)
                    condition_curves[method] = (recall, precision)
                    rows.append({"boxes": boxes, "dynamic": dynamic, "lighting": lighting, "method": method,
                                 **metrics.as_dict()})
                    print(f"{boxes:8s} {dynamic:7s} {lighting:7s} {method:40s} P {metrics.precision:.3f} "
                          f"R {metrics.recall:.3f} R@P1 {metrics.max_recall_at_full_precision:.3f} "
                          f"AUC {metrics.pr_auc:.3f}", file=sys.stderr)
                curves[(boxes, dynamic, lighting)] = condition_curves
    args.out.mkdir(parents=True, exist_ok=True)
    for (boxes, dynamic, lighting), condition_curves in curves.items():
        keep = {k: v for k, v in condition_curves.items() if k in ("objects (paper)", "objects +tolerance 1 +align", "siamese",
                                                                    "fused (tolerance 1 + align + siamese)")}
        P.draw_pr_curves(keep, args.out / f"pr_{boxes}_{dynamic}_{lighting}.png",
                         f"{boxes} boxes, {dynamic} dynamic objects, {lighting} lighting")
    record = {
        "dataset": str(args.dataset), "split": args.split, "detector": str(args.detector), "siamese": str(args.siamese),
        "library": library.to_mapping(), "object_weight": args.object_weight,
        "thresholds": {"objects": OBJECT_THRESHOLD, "siamese": SIAMESE_THRESHOLD, "fused": FUSED_THRESHOLD},
        "map_frames": int(len(map_frames)), "queries": {lighting: lighting_of.count(lighting) for lighting in ("same", "changed")},
        "rows": rows, "seconds": round(time.perf_counter() - started, 1),
    }
    atomic_write_text(args.out / "object_loops.json", json.dumps(record, indent=2) + "\n")
    _visits_figure(args.dataset, args.split, names, library, frames, args.out / "visits.png")
    lines = ["| boxes | dynamic | lighting | method | precision | recall | max recall @ P=1 | PR-AUC | positives |",
             "|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        lines.append(f"| {row['boxes']} | {row['dynamic']} | {row['lighting']} | {row['method']} | {row['precision']:.3f} | "
                     f"{row['recall']:.3f} | {row['max_recall_at_full_precision']:.3f} | {row['pr_auc']:.3f} | "
                     f"{row['positives']}/{row['queries']} |")
    atomic_write_text(args.out / "object_loops.md", "\n".join(lines) + "\n")
    print(f"-> {args.out}/object_loops.md, object_loops.json ({record['seconds']} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
