"""``vloc-runtime loop``: loop-closure queries over an image sequence with an exported Siamese branch.

Frames are the images of ``--images`` in sorted file-name order. Each frame is compared
with every keyframe stored at least ``--min-gap`` frames earlier; the best one, its
distance and the decision (distance <= the model's validation threshold, or
``--threshold``) are written as CSV:

    frame,image,best_keyframe,best_keyframe_image,distance,loop,matched_against

``--database DIR`` instead matches every frame against a fixed map built from the images
of DIR (e.g. a flight's localization pass against its learning pass), with no frame gap.
``matched_against`` (and a line on stderr) says which it was: the ``--database`` folder,
or the ``--images`` folder itself when frames were matched against earlier frames of
the same pass. Matching a pass against itself can only find the places it revisits; to
localise a second flight over the same ground, give the first one as ``--database``.

``--top-k K`` writes the K best keyframes of each frame instead, best first, one row each
(exact linear scan over the same keyframes, so rank 1 is the default output's match):

    frame,image,rank,keyframe,keyframe_image,distance,loop,matched_against

``rank`` counts from 1; ``loop`` is 1 where that keyframe's distance is within the
threshold. A frame with no searchable keyframe yet gets one row with rank 0, keyframe -1.

``--method objects`` (seed 001) detects loops from objects instead: ``--model`` is a detector
(vloc-export of a detection run) whose ONNX metadata carries its semantic library (or give
``--library configs/library/<name>.yaml``); only confident objects of the library's static
classes describe a frame, a frame matches the key historical frames of the same class-count
signature by the mean IoU of same-class boxes, a loop when above ``--threshold`` (default 0.8),
otherwise it becomes a key frame (``docs/object_loops.md``). ``--tolerance 1`` and ``--align``
are the extensions. ``--labels DIR`` (with ``--names dataset.yaml``) takes the boxes from YOLO
label files instead of a detector (oracle boxes). ``--method fused`` adds a Siamese model
(``--siamese-model``): each frame's best earlier frame by the weighted mean of the object and the
Siamese similarity (``--object-weight``, default 0.5), a loop when above ``--threshold`` (default
0.5). These two write ``--out DIR/loops.csv``:

    frame,image,loop,matched_frame,matched_image,similarity,signature,objects,keyframe

and, with ``--truth loop_truth.csv`` (image,reference,footprint_iou,loop as written by
``vloc-data generate objects``), ``DIR/pr_curve.png`` and ``DIR/metrics.json`` (precision and
recall at the threshold, max recall at 100 % precision, PR-AUC; every earlier frame a candidate).

Examples::

    vloc-runtime loop --method objects --model objects_yolov8n_cpu.onnx \\
        --images datasets/objects_small/images/test --truth datasets/objects_small/loop_truth/test.csv --out loops/
    vloc-runtime loop --method fused --model detector.onnx --siamese-model siamese.onnx --images seq/ --out fused/
    vloc-runtime loop --model m.onnx --images flight_small/loop/localization/images \\
        --database flight_small/loop/learning/images --out loops.csv
    vloc-runtime loop --model m.onnx --images queries/ --database map/ --top-k 5 --out top5.csv
    vloc-runtime loop --model siamese_yolov5.onnx --images sequence/ --min-gap 20 --out loops.csv
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import sys
from pathlib import Path

import cv2
import numpy as np

from vloc_runtime.formats import FormatError, atomic_write_text
from vloc_runtime.images import list_images
from vloc_runtime.loop import BACKENDS
from vloc_runtime.progress import progress
from vloc_runtime.subcommands import CommandError

COLUMNS = ("frame", "image", "best_keyframe", "best_keyframe_image", "distance", "loop", "matched_against")
TOP_K_COLUMNS = ("frame", "image", "rank", "keyframe", "keyframe_image", "distance", "loop", "matched_against")


def read_frame(path: Path):
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FormatError(path, "cannot decode image (corrupt or not an image)")
    return image


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument("--method", choices=("siamese", "objects", "fused"), default="siamese",
                        help="siamese embeddings (default), objects (seed 001's mean-IoU rule) or fused (both)")
    parser.add_argument("--model", type=Path, default=None,
                        help="exported Siamese branch (--method siamese) or detector (objects, fused)")
    parser.add_argument("--images", required=True, type=Path, help="folder of frames, processed in sorted file-name order")
    parser.add_argument("--out", type=Path, default=None, help="CSV to write (default: stdout); --method objects/fused: a folder")
    parser.add_argument("--database", type=Path, default=None, help="folder of map images to match against instead of earlier frames")
    parser.add_argument("--threshold", type=float, default=None, help="siamese: loop if distance <= this (default: the model's validation threshold); objects/fused: loop if similarity > this (default 0.8 / 0.5)")
    parser.add_argument("--min-gap", type=int, default=20, help="a keyframe is searchable only this many frames later (default 20)")
    parser.add_argument("--keyframe-every", type=int, default=1, help="store every N-th frame as a keyframe (default 1)")
    parser.add_argument("--backend", choices=BACKENDS, default="auto",
                        help="keyframe search: exact scan, or FAISS / hnswlib (pip install vloc-runtime[index]); auto = exact")
    parser.add_argument("--top-k", type=int, default=None, metavar="K", help="write the K best keyframes per frame, one row each (exact scan)")
    parser.add_argument("--batch-size", type=int, default=32, help="--top-k: images per onnxruntime call (default 32)")
    parser.add_argument("--quiet", action="store_true", help="no progress output on stderr")
    objects = parser.add_argument_group("--method objects / fused")
    objects.add_argument("--library", type=Path, default=None, help="semantic library YAML/JSON (default: the detector's metadata)")
    objects.add_argument("--labels", type=Path, default=None, help="YOLO label folder: oracle boxes instead of a detector")
    objects.add_argument("--names", type=Path, default=None, help="--labels: dataset.yaml giving the class names")
    objects.add_argument("--tolerance", type=int, default=0, help="compare signatures up to this many objects apart (default 0)")
    objects.add_argument("--align", action="store_true", help="align the boxes by a homography of their centres before the IoU")
    objects.add_argument("--siamese-model", type=Path, default=None, help="--method fused: exported Siamese branch")
    objects.add_argument("--object-weight", type=float, default=0.5, help="--method fused: weight of the object similarity")
    objects.add_argument("--truth", type=Path, default=None, help="loop truth CSV: writes pr_curve.png and metrics.json")


def describe_matching(args: argparse.Namespace, frames: int, map_images: int | None) -> str:
    """The stderr line saying which pass is matched against which."""
    if args.database is not None:
        return f"loop: matching the {frames} frames of {args.images} against the {map_images} map images of {args.database}"
    return (f"loop: matching the {frames} frames of {args.images} against earlier frames of the same folder "
            f"(at least {args.min_gap} frames back); to match a pass against a map of another pass, give --database DIR")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from vloc_runtime.embedding import SiameseEmbedder

    if args.method != "siamese":
        return _object_loops(args)
    if args.model is None:
        raise CommandError("--method siamese needs --model (an exported Siamese branch)")
    if args.top_k is not None and args.top_k < 1:
        raise CommandError(f"--top-k must be at least 1, got {args.top_k}")
    embedder = SiameseEmbedder(args.model)
    frames = list_images(args.images)
    map_images = list_images(args.database) if args.database is not None else None
    threshold = embedder.distance_threshold if args.threshold is None else args.threshold
    if not math.isfinite(threshold):
        raise CommandError(f"{args.model}: the model carries no validation distance threshold (exported before validation); pass --threshold")
    if not args.quiet:
        print(describe_matching(args, len(frames), len(map_images) if map_images is not None else None), file=sys.stderr)
    matched_against = str(args.database if args.database is not None else args.images)
    if args.top_k is None:
        text, loops = _best_matches(args, embedder, frames, map_images, threshold, matched_against)
    else:
        text, loops = _top_k_matches(args, embedder, frames, map_images, threshold, matched_against)
    if args.out is None:
        sys.stdout.write(text)
    else:
        atomic_write_text(args.out, text)
        if not args.quiet:
            print(f"{len(frames)} frames, {loops} loop closures (threshold {threshold:.4g}) -> {args.out}", file=sys.stderr)
    return 0


def _best_matches(args, embedder, frames: list[Path], map_images: list[Path] | None, threshold: float, matched_against: str) -> tuple[str, int]:
    """The default output: each frame's best keyframe through :class:`vloc_runtime.loop.LoopDetector`."""
    from vloc_runtime.loop import LoopDetector

    detector = LoopDetector(embedder.embedding_dim, embedder.distance, threshold, args.min_gap, args.keyframe_every, args.backend)
    keyframe_names: dict[int, str] = {}
    if map_images is not None:
        for index, path in enumerate(progress(map_images, "map", minimum=1, enabled=not args.quiet)):
            detector.add_keyframe(index, embedder(read_frame(path)), searchable_now=True)
            keyframe_names[index] = str(path)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(COLUMNS)
    loops = 0
    for frame, path in enumerate(progress(frames, "frames", minimum=1, enabled=not args.quiet)):
        result = detector.query(frame, embedder(read_frame(path)), store=map_images is None)
        if map_images is None:
            keyframe_names[frame] = str(path)
        match = result.match
        loops += int(result.is_loop)
        writer.writerow([
            frame,
            str(path),
            match.keyframe if match else -1,
            keyframe_names.get(match.keyframe, "") if match else "",
            f"{match.distance:.6g}" if match else "",
            int(result.is_loop),
            matched_against,
        ])  # fmt: skip
    return buffer.getvalue(), loops


def searchable_keyframes(frame: int, min_gap: int, keyframe_every: int) -> np.ndarray:
    """Frames of the same pass that ``frame`` may match: every ``keyframe_every``-th, ``min_gap`` or more back.

    The rule of :class:`vloc_runtime.loop.LoopDetector` (a keyframe becomes searchable
    ``min_gap`` frames after it was stored); ``tests/test_runtime_loop.py`` checks that rank 1
    here is the detector's match.
    """
    return np.arange(0, max(frame - min_gap + 1, 0), keyframe_every)


def _top_k_matches(args, embedder, frames: list[Path], map_images: list[Path] | None, threshold: float, matched_against: str) -> tuple[str, int]:
    """The K nearest keyframes of every frame, by an exact scan of all embeddings."""
    from vloc_runtime.commands.embed import embed_images
    from vloc_runtime.embedding import embedding_distance

    if args.min_gap < 1 or args.keyframe_every < 1:
        raise CommandError(f"--min-gap and --keyframe-every must be at least 1, got {args.min_gap} and {args.keyframe_every}")
    queries = embed_images(embedder, frames, args.batch_size, "frames", not args.quiet)
    if map_images is not None:
        keys, key_names = embed_images(embedder, map_images, args.batch_size, "map", not args.quiet), [str(p) for p in map_images]
    else:
        keys, key_names = queries, [str(p) for p in frames]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(TOP_K_COLUMNS)
    loops = 0
    for frame, (path, query) in enumerate(zip(frames, queries)):
        candidates = np.arange(len(keys)) if map_images is not None else searchable_keyframes(frame, args.min_gap, args.keyframe_every)
        if candidates.size == 0:
            writer.writerow([frame, str(path), 0, -1, "", "", 0, matched_against])
            continue
        distances = embedding_distance(query, keys[candidates], embedder.distance)
        order = np.argsort(distances, kind="stable")[: args.top_k]
        loops += int(distances[order[0]] <= threshold)
        for rank, position in enumerate(order, start=1):
            keyframe = int(candidates[position])
            distance = float(distances[position])
            writer.writerow([frame, str(path), rank, keyframe, key_names[keyframe], f"{distance:.6g}", int(distance <= threshold), matched_against])
    return buffer.getvalue(), loops


def _object_loops(args: argparse.Namespace) -> int:
    """--method objects / fused: rows per frame in DIR/loops.csv, PR curve and metrics with --truth."""
    import json

    from vloc_runtime import object_loop_pipeline as P
    from vloc_runtime.object_loop import ObjectLoopDetector, signature

    if args.out is None:
        raise CommandError(f"--method {args.method} writes a folder: give --out DIR")
    if (args.model is None) == (args.labels is None):
        raise CommandError(f"--method {args.method} needs exactly one of --model (a detector) and --labels (oracle boxes)")
    if args.method == "fused" and args.siamese_model is None:
        raise CommandError("--method fused needs --siamese-model (an exported Siamese branch)")
    if args.tolerance < 0:
        raise CommandError(f"--tolerance must be >= 0, got {args.tolerance}")
    frames = list_images(args.images)
    objects, library = _frame_objects(args, frames)
    places = P.library_objects(objects, library)
    threshold = args.threshold if args.threshold is not None else (0.8 if args.method == "objects" else 0.5)
    candidates = lambda query: np.arange(query)  # noqa: E731 (every earlier frame)
    score = P.object_scores(places, args.tolerance, args.align)
    if args.method == "fused":
        from vloc_runtime.commands.embed import embed_images
        from vloc_runtime.embedding import SiameseEmbedder, embedding_distance

        embedder = SiameseEmbedder(args.siamese_model)
        embeddings = embed_images(embedder, frames, args.batch_size, "siamese", not args.quiet)
        siamese = P.siamese_scores(embeddings, lambda q, k: embedding_distance(q, k, embedder.distance),
                                   embedder.distance_threshold if math.isfinite(embedder.distance_threshold) else 1.0)
        score = P.fused_scores(score, siamese, args.object_weight)
    best = P.best_matches(range(len(frames)), candidates, score)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(("frame", "image", "loop", "matched_frame", "matched_image", "similarity", "signature", "objects", "keyframe"))
    loops = 0
    if args.method == "objects":
        detector = ObjectLoopDetector(library, threshold, args.tolerance, args.align)
        for frame, (path, detections) in enumerate(zip(frames, objects)):
            result = detector.process(frame, detections)
            loops += int(result.is_loop)
            writer.writerow([frame, str(path), int(result.is_loop), result.matched_frame,
                             str(frames[result.matched_frame]) if result.matched_frame >= 0 else "",
                             f"{result.similarity:.6g}" if result.matched_frame >= 0 else "", result.signature,
                             len(places[frame]), int(result.became_keyframe)])
    else:
        for frame, (path, match) in enumerate(zip(frames, best)):
            is_loop = match.match >= 0 and match.score > threshold
            loops += int(is_loop)
            writer.writerow([frame, str(path), int(is_loop), match.match, str(frames[match.match]) if match.match >= 0 else "",
                             f"{match.score:.6g}" if match.match >= 0 else "", signature(places[frame]),
                             len(places[frame]), int(not is_loop)])
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "loops.csv", buffer.getvalue())
    if args.truth is not None:
        truth = P.read_loop_truth(args.truth)
        names = [path.name for path in frames]
        scores, right, _, positives = P.judge(best, lambda q, m: truth.is_loop(names[q], names[m]),
                                              lambda q: any(truth.is_loop(names[q], names[j]) for j in range(q)))
        metrics = P.loop_metrics(scores, right, positives, threshold)
        _, precision, recall = P.pr_curve(scores, right, positives)
        P.draw_pr_curves({args.method: (recall, precision)}, args.out / "pr_curve.png", f"vloc-runtime loop --method {args.method}")
        atomic_write_text(args.out / "metrics.json", json.dumps({"method": args.method, "library": library.name,
                                                                 "tolerance": args.tolerance, "align": args.align,
                                                                 **metrics.as_dict()}, indent=2) + "\n")
    if not args.quiet:
        print(f"{len(frames)} frames, {loops} loop closures (threshold {threshold:.4g}) -> {args.out}", file=sys.stderr)
    return 0


def _frame_objects(args: argparse.Namespace, frames: list[Path]):
    """Each frame's objects (detector or oracle labels) and the semantic library to judge them by."""
    from vloc_runtime import object_loop_pipeline as P
    from vloc_runtime.semantic_library import read_library

    if args.labels is not None:
        if args.names is None or args.library is None:
            raise CommandError("--labels needs --names (a dataset.yaml with the class names) and --library")
        import yaml

        spec = yaml.safe_load(args.names.read_text()) if args.names.is_file() else None
        if not isinstance(spec, dict) or "names" not in spec:
            raise FormatError(args.names, "expected a dataset YAML with 'names'")
        names = list(spec["names"].values()) if isinstance(spec["names"], dict) else list(spec["names"])
        library = read_library(args.library)
        library.check_classes(names, str(args.names))
        objects = []
        for path in frames:
            height, width = read_frame(path).shape[:2]
            objects.append(P.read_label_objects(args.labels / f"{path.stem}.txt", names, width, height))
        return objects, library
    from vloc_runtime.detection import Detector
    from vloc_runtime.model import load_onnx

    detector = Detector(load_onnx(args.model, "detect"))
    library = read_library(args.library) if args.library is not None else P.library_of_model(detector.model)
    library.check_classes(detector.names, str(args.model))
    detector.conf_threshold = min(detector.conf_threshold, library.lowest_threshold)
    objects = [P.detected_objects(detector(read_frame(path)))
               for path in progress(frames, "detect", minimum=1, enabled=not args.quiet)]
    return objects, library
