"""The object-loop table (seed 001, issue 12): objects (paper rule and extensions), Siamese and fused, measured.

Map = the first visit (visit 0, noon, clear) of the split's places; queries = visit 1 (``same``
lighting: noon, clear) or visits 2+ (``changed``: evening/dusk/overcast, haze/rain), each matched
against every map frame. Truth: ``loop_truth/<split>.csv`` (ground-footprint IoU >= 0.4). Boxes:
``oracle`` (the label files: the matching rule alone) or ``detector`` (the exported detector's
boxes, library filter at its confidence threshold) or ``detector (val choices)`` (the same boxes, with
the library -- per-class or global confidences, classes the detector finds -- and the fused object weight
chosen on the val split, ``--choose-on``; see ``_choose_on``). Dynamic objects: ``with`` (``images/``) or
``without`` (``static/images/``, the same frames rendered without movers; test split only).

Per row: precision and recall at the method's threshold (objects 0.8 as the paper, Siamese 0.5 =
the model's distance threshold, fused 0.5), max recall at 100 % precision and PR-AUC
(``vloc_runtime.object_loop_pipeline``). Writes ``<out>/object_loops.json``, ``<out>/object_loops.md``,
PR curves ``<out>/pr_<boxes>_<dynamic>_<lighting>.png`` and the val-chosen library
``<out>/library_val.json`` (``vloc-runtime loop --library``).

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
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import yaml
from vloc_runtime import object_loop_pipeline as P
from vloc_runtime.commands.embed import embed_images
from vloc_runtime.detection import Detector, box_iou, match_by_score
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


CHOICE_CONFIDENCE = 0.05  # detections kept for the val choices (every threshold tried is above it)
THRESHOLD_GRID = np.round(np.arange(0.1, 0.951, 0.05), 2)
MIN_F1_GRID = (0.0, 0.25, 0.5)
GLOBAL_GRID = (0.25, 0.5)
WEIGHT_GRID = (0.25, 0.5, 0.75)


def _class_f1_thresholds(detections, labels, library) -> dict[str, tuple[float, float]]:
    """Per static class: (threshold, F1) maximising the detection F1 at IoU 0.5 (greedy by score, highest
    threshold on ties: precision first), from frames' detections and label objects."""
    out = {}
    for name in library.static:
        scores, hits, truths = [], [], 0
        for found, truth in zip(detections, labels):
            keep = [i for i, n in enumerate(found.class_names) if library.canonical(n) == name]
            gt = [j for j, n in enumerate(truth.class_names) if library.canonical(n) == name]
            truths += len(gt)
            if not keep:
                continue
            ious = box_iou(found.boxes[keep], truth.boxes[gt]) if gt else np.zeros((len(keep), 0))
            for row, column, _ in match_by_score(ious, found.scores[keep], np.zeros(len(keep)), np.zeros(len(gt)), 0.5):
                scores.append(found.scores[keep][row])
                hits.append(column >= 0)
        scores, hits = np.array(scores), np.array(hits, bool)
        best = (1.0, 0.0)
        for threshold in THRESHOLD_GRID:
            above = scores >= threshold
            f1 = 2 * int((hits & above).sum()) / max(int(above.sum()) + truths, 1)
            if f1 >= best[1]:
                best = (float(threshold), f1)
        out[name] = best
    return out


def _methods(places, siamese, object_weight: float) -> dict:
    methods = {name: (P.object_scores(places, tol, align), OBJECT_THRESHOLD) for name, (tol, align) in OBJECT_VARIANTS.items()}
    methods["siamese"] = (siamese, SIAMESE_THRESHOLD)
    methods["fused (paper + siamese)"] = (P.fused_scores(methods["objects (paper)"][0], siamese, object_weight),
                                          FUSED_THRESHOLD)
    methods["fused (tolerance 1 + align + siamese)"] = (
        P.fused_scores(methods["objects +tolerance 1 +align"][0], siamese, object_weight), FUSED_THRESHOLD)
    return methods


def _judge(methods: dict, queries, map_frames, truth, frames) -> dict:
    """method -> (LoopMetrics, recall curve, precision curve)."""
    out = {}
    for method, (score, threshold) in methods.items():
        best = P.best_matches(queries, lambda q: map_frames, score)
        scores, right, _, positives = P.judge(best, lambda q, m: truth.is_loop(frames[q], frames[m]),
                                              lambda q: any(truth.is_loop(frames[q], frames[j]) for j in map_frames))
        _, precision, recall = P.pr_curve(scores, right, positives)
        out[method] = (P.loop_metrics(scores, right, positives, threshold), recall, precision)
    return out


def _split_frames(dataset: Path, split: str):
    visits = sorted(_visits(dataset, split), key=lambda row: row["image"])
    frames = [Path(row["image"]).name for row in visits]
    visit_of = [int(row["visit"]) for row in visits]
    return frames, visit_of, [row["lighting"] for row in visits]


def _choose_on(dataset: Path, split: str, names, detector: Detector, library, embedder) -> dict:
    """The detector library (per-class or global confidences, classes the detector finds kept) and the fused
    object weight that maximise, on ``split`` (never the test split), max recall at 100 % precision
    (PR-AUC on ties): the library by the mean over the four object rows, the weight by the fused
    (tolerance 1 + align + Siamese) row; queries = every later visit, map = visit 0, dynamic objects in."""
    frames, visit_of, _ = _split_frames(dataset, split)
    truth = P.read_loop_truth(dataset / "loop_truth" / f"{split}.csv")
    map_frames = np.array([i for i, v in enumerate(visit_of) if v == 0])
    queries = [i for i, v in enumerate(visit_of) if v > 0]
    kept = detector.conf_threshold
    detector.conf_threshold = CHOICE_CONFIDENCE
    detections, _ = _objects(dataset, "", names, frames, detector, split)
    detector.conf_threshold = kept
    labels, _ = _objects(dataset, "", names, frames, None, split)
    f1 = _class_f1_thresholds(detections, labels, library)
    candidates = {f"global {t:.2f}": replace(library, name=f"{library.name}@{split}", confidence_threshold=t,
                                             class_thresholds={}) for t in GLOBAL_GRID}
    for min_f1 in MIN_F1_GRID:
        static = tuple(n for n in library.static if f1[n][1] > min_f1)
        if static:
            candidates[f"per-class F1, classes with F1 > {min_f1:.2f}"] = replace(
                library, name=f"{library.name}@{split}", static=static,
                class_thresholds={n: f1[n][0] for n in static})
    embeddings = embed_images(embedder, [dataset / "images" / split / f for f in frames], 32, "siamese", False)
    siamese = P.siamese_scores(embeddings, lambda q, k: embedding_distance(q, k, embedder.distance),
                               embedder.distance_threshold)
    tried = []
    for label, candidate in candidates.items():
        judged = _judge(_methods(P.library_objects(detections, candidate), siamese, 0.5), queries, map_frames, truth, frames)
        rows = [judged[m][0] for m in OBJECT_VARIANTS]
        key = (float(np.mean([r.max_recall_at_full_precision for r in rows])), float(np.mean([r.pr_auc for r in rows])))
        tried.append({"library": label, "mean_max_recall_at_p1": round(key[0], 4), "mean_pr_auc": round(key[1], 4),
                      "_key": key, "_library": candidate})
        print(f"{split}: {label:40s} objects mean R@P1 {key[0]:.3f} AUC {key[1]:.3f}", file=sys.stderr)
    chosen = max(tried, key=lambda row: row["_key"])  # first on ties: the simpler global thresholds come first
    places = P.library_objects(detections, chosen["_library"])
    weights = []
    for weight in WEIGHT_GRID:
        metrics = _judge(_methods(places, siamese, weight), queries, map_frames, truth, frames)
        fused = metrics["fused (tolerance 1 + align + siamese)"][0]
        weights.append({"object_weight": weight, "max_recall_at_p1": fused.max_recall_at_full_precision,
                        "pr_auc": fused.pr_auc, "_key": (fused.max_recall_at_full_precision, fused.pr_auc)})
        print(f"{split}: object weight {weight:.2f} fused R@P1 {fused.max_recall_at_full_precision:.3f} "
              f"AUC {fused.pr_auc:.3f}", file=sys.stderr)
    weight = max(weights, key=lambda row: row["_key"])["object_weight"]
    return {"split": split, "library": chosen["_library"], "library_choice": chosen["library"], "object_weight": weight,
            "class_f1": {n: {"threshold": t, "f1": round(v, 4)} for n, (t, v) in f1.items()},
            "libraries_tried": [{k: v for k, v in row.items() if not k.startswith("_")} for row in tried],
            "weights_tried": [{k: v for k, v in row.items() if not k.startswith("_")} for row in weights]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, default=Path("datasets/objects_small"))
    parser.add_argument("--split", default="test")
    parser.add_argument("--detector", type=Path, required=True, help="exported detector ONNX (carries the library)")
    parser.add_argument("--siamese", type=Path, required=True, help="exported Siamese branch ONNX")
    parser.add_argument("--library", type=Path, default=None, help="library YAML (default: the detector's metadata)")
    parser.add_argument("--object-weight", type=float, default=0.5)
    parser.add_argument("--choose-on", default="val",
                        help="split on which the 'detector (val choices)' rows pick their library and fused weight "
                             "('none': no such rows); never the --split")
    parser.add_argument("--out", type=Path, default=Path("outputs/object_loops"))
    args = parser.parse_args(argv)
    if args.choose_on == args.split:
        raise SystemExit(f"--choose-on {args.choose_on}: the choices must come from another split than --split")
    started = time.perf_counter()
    spec = yaml.safe_load((args.dataset / "dataset.yaml").read_text())
    names = list(spec["names"])
    detector = Detector(load_onnx(args.detector, "detect"))
    library = read_library(args.library) if args.library else P.library_of_model(detector.model)
    embedder = SiameseEmbedder(args.siamese)
    choice = None if args.choose_on == "none" else _choose_on(args.dataset, args.choose_on, names, detector, library, embedder)
    libraries = {"detector": (library, args.object_weight)}
    if choice is not None:
        libraries[f"detector ({choice['split']} choices)"] = (choice["library"], choice["object_weight"])
    detector.conf_threshold = min([detector.conf_threshold, *(lib.lowest_threshold for lib, _ in libraries.values())])
    truth = P.read_loop_truth(args.dataset / "loop_truth" / f"{args.split}.csv")
    frames, visit_of, lighting_of = _split_frames(args.dataset, args.split)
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
        detected, _ = _objects(args.dataset, folder, names, frames, detector, args.split)
        labelled, _ = _objects(args.dataset, folder, names, frames, None, args.split)
        sources = {"oracle": (labelled, library, args.object_weight)}
        sources.update({boxes: (detected, lib, weight) for boxes, (lib, weight) in libraries.items()})
        for boxes, (objects, boxes_library, weight) in sources.items():
            methods = _methods(P.library_objects(objects, boxes_library), siamese, weight)
            for lighting in ("same", "changed"):
                queries = [i for i, name in enumerate(lighting_of) if name == lighting]
                judged = _judge(methods, queries, map_frames, truth, frames)
                for method, (metrics, _, _) in judged.items():
                    rows.append({"boxes": boxes, "dynamic": dynamic, "lighting": lighting, "method": method,
                                 **metrics.as_dict()})
                    print(f"{boxes:8s} {dynamic:7s} {lighting:7s} {method:40s} P {metrics.precision:.3f} "
                          f"R {metrics.recall:.3f} R@P1 {metrics.max_recall_at_full_precision:.3f} "
                          f"AUC {metrics.pr_auc:.3f}", file=sys.stderr)
                curves[(boxes, dynamic, lighting)] = {m: (r, p) for m, (_, r, p) in judged.items()}
    args.out.mkdir(parents=True, exist_ok=True)
    for (boxes, dynamic, lighting), condition_curves in curves.items():
        keep = {k: v for k, v in condition_curves.items() if k in ("objects (paper)", "objects +tolerance 1 +align", "siamese",
                                                                    "fused (tolerance 1 + align + siamese)")}
        tag = boxes.split(" ")[0] + ("_choices" if "choices" in boxes else "")
        P.draw_pr_curves(keep, args.out / f"pr_{tag}_{dynamic}_{lighting}.png",
                         f"{boxes} boxes, {dynamic} dynamic objects, {lighting} lighting")
    record = {
        "dataset": str(args.dataset), "split": args.split, "detector": str(args.detector), "siamese": str(args.siamese),
        "library": library.to_mapping(), "object_weight": args.object_weight,
        "thresholds": {"objects": OBJECT_THRESHOLD, "siamese": SIAMESE_THRESHOLD, "fused": FUSED_THRESHOLD},
        "map_frames": int(len(map_frames)), "queries": {lighting: lighting_of.count(lighting) for lighting in ("same", "changed")},
        "choices": None if choice is None else {**choice, "library": choice["library"].to_mapping()},
        "rows": rows, "seconds": round(time.perf_counter() - started, 1),
    }
    atomic_write_text(args.out / "object_loops.json", json.dumps(record, indent=2) + "\n")
    if choice is not None:  # for vloc-runtime loop --library
        atomic_write_text(args.out / f"library_{choice['split']}.json", choice["library"].to_json() + "\n")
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
