"""``vloc-runtime loop``: loop-closure queries over an image sequence with an exported Siamese branch.

Frames are the images of ``--images`` in sorted file-name order. Each frame is compared
with every keyframe stored at least ``--min-gap`` frames earlier; the best one, its
distance and the decision (distance <= the model's validation threshold, or
``--threshold``) are written as CSV:

    frame,image,best_keyframe,best_keyframe_image,distance,loop

``--database DIR`` instead matches every frame against a fixed map built from the images
of DIR (e.g. a flight's learning pass against its localization pass), with no frame gap.

Examples::

    vloc-runtime loop --model siamese_yolov5.onnx --images flight/loop/learning/images --out loops.csv
    vloc-runtime loop --model m.onnx --images flight/loop/localization/images --database flight/loop/learning/images
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import sys
from pathlib import Path

import cv2

from vloc_runtime.formats import FormatError, atomic_write_text
from vloc_runtime.images import list_images
from vloc_runtime.subcommands import CommandError

COLUMNS = ("frame", "image", "best_keyframe", "best_keyframe_image", "distance", "loop")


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
    parser.add_argument("--quiet", action="store_true", help="no progress output on stderr")


def run(args: argparse.Namespace) -> int:
    from vloc_runtime.embedding import SiameseEmbedder
    from vloc_runtime.loop import LoopDetector

    embedder = SiameseEmbedder(args.model)
    frames = list_images(args.images)
    threshold = embedder.distance_threshold if args.threshold is None else args.threshold
    if not math.isfinite(threshold):
        raise CommandError(f"{args.model}: the model carries no validation distance threshold (exported before validation); pass --threshold")
    detector = LoopDetector(embedder.embedding_dim, embedder.distance, threshold, args.min_gap, args.keyframe_every, args.backend)
    keyframe_names: dict[int, str] = {}
    if args.database is not None:
        map_images = list_images(args.database)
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
        result = detector.query(frame, embedder(read_frame(path)), store=args.database is None)
        if args.database is None:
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
        ])  # fmt: skip
        progress.update(frame + 1)
    if args.out is None:
        sys.stdout.write(buffer.getvalue())
    else:
        atomic_write_text(args.out, buffer.getvalue())
        if not args.quiet:
            print(f"{len(frames)} frames, {loops} loop closures (threshold {threshold:.4g}) -> {args.out}", file=sys.stderr)
    return 0
