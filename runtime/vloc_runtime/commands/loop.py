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

Examples::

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
from vloc_runtime.subcommands import CommandError

COLUMNS = ("frame", "image", "best_keyframe", "best_keyframe_image", "distance", "loop", "matched_against")
TOP_K_COLUMNS = ("frame", "image", "rank", "keyframe", "keyframe_image", "distance", "loop", "matched_against")


def read_frame(path: Path):
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FormatError(path, "cannot decode image (corrupt or not an image)")
    return image


class _Progress:
    """A one-line progress counter on stderr (the runtime carries no progress-bar dependency)."""

    def __init__(self, total: int, label: str, enabled: bool):
        self.total, self.label, self.enabled = total, label, enabled and sys.stderr.isatty()

    def update(self, done: int) -> None:
        if self.enabled and (done == self.total or done % 10 == 0):
            print(f"\r{self.label}: {done}/{self.total}", end="" if done < self.total else "\n", file=sys.stderr, flush=True)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument("--model", required=True, type=Path, help="exported Siamese branch (vloc-export of a siamese run)")
    parser.add_argument("--images", required=True, type=Path, help="folder of frames, processed in sorted file-name order")
    parser.add_argument("--out", type=Path, default=None, help="CSV to write (default: stdout)")
    parser.add_argument("--database", type=Path, default=None, help="folder of map images to match against instead of earlier frames")
    parser.add_argument("--threshold", type=float, default=None, help="loop if distance <= this (default: the model's validation threshold)")
    parser.add_argument("--min-gap", type=int, default=20, help="a keyframe is searchable only this many frames later (default 20)")
    parser.add_argument("--keyframe-every", type=int, default=1, help="store every N-th frame as a keyframe (default 1)")
    parser.add_argument("--backend", choices=("auto", "linear", "faiss"), default="auto", help="keyframe search (faiss needs faiss-cpu)")
    parser.add_argument("--top-k", type=int, default=None, metavar="K", help="write the K best keyframes per frame, one row each (exact scan)")
    parser.add_argument("--batch-size", type=int, default=32, help="--top-k: images per onnxruntime call (default 32)")
    parser.add_argument("--quiet", action="store_true", help="no progress output on stderr")


def describe_matching(args: argparse.Namespace, frames: int, map_images: int | None) -> str:
    """The stderr line saying which pass is matched against which."""
    if args.database is not None:
        return f"loop: matching the {frames} frames of {args.images} against the {map_images} map images of {args.database}"
    return (f"loop: matching the {frames} frames of {args.images} against earlier frames of the same folder "
            f"(at least {args.min_gap} frames back); to match a pass against a map of another pass, give --database DIR")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from vloc_runtime.embedding import SiameseEmbedder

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
        progress = _Progress(len(map_images), "map", not args.quiet)
        for index, path in enumerate(map_images):
            detector.add_keyframe(index, embedder(read_frame(path)), searchable_now=True)
            keyframe_names[index] = str(path)
            progress.update(index + 1)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(COLUMNS)
    progress = _Progress(len(frames), "frames", not args.quiet)
    loops = 0
    for frame, path in enumerate(frames):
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
        progress.update(frame + 1)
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
