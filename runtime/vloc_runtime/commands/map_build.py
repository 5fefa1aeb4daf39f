"""``vloc-runtime map-build``: the keyframe map of a learning flight, for ``vloc-runtime localize``.

A keyframe is stored every ``--lsr`` metres of travelled distance (the learning-pass
spacing of seed 000, LSR), measured along the poses: the first frame, then each frame whose
cumulative path length reaches the next LSR mark (within 5 % of LSR, so a pass recorded
every 0.125 m gives every frame at --lsr 0.125 and every second at 0.25). Each keyframe
keeps its image id (file name), timestamp, camera-to-world pose, the image's path
(relative to the map folder) and its Siamese embedding. ``map.json`` records the model
(path, SHA-256, metadata), the LSR and the learning pass it came from, so ``localize`` can
refuse a map made with another model and say which map it matched against.

``--poses`` is a TUM (or KITTI) file with one pose per image in sorted file-name order
(the synthetic flight's ``poses.txt``).

Examples::

    vloc-runtime map-build --model siamese_yolov5.onnx --images datasets/flight/loop/learning/images \\
        --poses datasets/flight/loop/learning/poses.txt --lsr 0.125 --out maps/loop
    vloc-runtime map-build --model m.onnx --images LEARNING/images --poses LEARNING/poses.txt --lsr 0.5 --out maps/loop_lsr050
"""

from __future__ import annotations

import argparse
import hashlib
import math
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from vloc_runtime.formats import FormatError, read_trajectory
from vloc_runtime.images import list_images
from vloc_runtime.progress import progress
from vloc_runtime.subcommands import CommandError

EMBED_BATCH = 16


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def keyframe_rows(positions: np.ndarray, lsr_m: float, tolerance: float = 0.05) -> list[int]:
    """Rows of frames stored every ``lsr_m`` metres of cumulative path length (the first frame always)."""
    if not (math.isfinite(lsr_m) and lsr_m > 0):
        raise CommandError(f"--lsr {lsr_m!r}: expected a positive number of metres")
    steps = np.linalg.norm(np.diff(np.asarray(positions, dtype=np.float64), axis=0), axis=1)
    travelled = np.concatenate([[0.0], np.cumsum(steps)])
    rows, next_mark = [0], lsr_m
    for row in range(1, len(travelled)):
        if travelled[row] >= next_mark - tolerance * lsr_m:
            rows.append(row)
            while next_mark <= travelled[row] + tolerance * lsr_m:
                next_mark += lsr_m
    return rows


def read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FormatError(path, "cannot decode image (corrupt or not an image)")
    return image


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument("--model", required=True, type=Path, help="exported Siamese branch (vloc-export of a siamese run)")
    parser.add_argument("--images", required=True, type=Path, help="learning-pass frames, in sorted file-name order")
    parser.add_argument("--poses", required=True, type=Path, help="TUM/KITTI poses, one per image in the same order")
    parser.add_argument("--lsr", type=float, default=0.125, help="metres of travel between stored keyframes (default 0.125)")
    parser.add_argument("--out", required=True, type=Path, help="map folder to write (replaced atomically)")
    parser.add_argument("--index", choices=("auto", "exact", "faiss", "hnsw"), default="auto",
                        help="keyframe search index (auto: exact up to --approximate-above keyframes)")
    parser.add_argument("--approximate-above", type=int, default=20000, help="auto index: HNSW above this many keyframes")
    parser.add_argument("--quiet", action="store_true", help="no progress output on stderr")


def run(args: argparse.Namespace) -> int:
    from vloc_runtime.embedding import SiameseEmbedder
    from vloc_runtime.keyframe_map import KeyframeMap

    started = time.perf_counter()
    if not args.model.is_file():
        raise CommandError(f"{args.model}: model file not found")
    images = list_images(args.images)
    trajectory = read_trajectory(args.poses)
    if len(trajectory) != len(images):
        raise CommandError(f"{args.poses} has {len(trajectory)} poses but {args.images} has {len(images)} images; "
                           "expected one pose per image in sorted file-name order")  # fmt: skip
    embedder = SiameseEmbedder(args.model)
    poses = trajectory.matrices()
    rows = keyframe_rows(poses[:, :3, 3], args.lsr)
    out = args.out.resolve()
    metadata = {
        "model": str(args.model.resolve()),
        "model_sha256": file_sha256(args.model),
        "model_metadata": {key: embedder.metadata[key] for key in sorted(embedder.metadata)},
        "distance_threshold": embedder.distance_threshold if math.isfinite(embedder.distance_threshold) else None,
        "lsr_m": args.lsr,
        "learning_images": str(args.images.resolve()),
        "learning_poses": str(args.poses.resolve()),
        "learning_frames": len(images),
    }
    keyframe_map = KeyframeMap(embedder.embedding_dim, embedder.distance, index=args.index,
                               approximate_above=args.approximate_above, metadata=metadata)  # fmt: skip
    keyframe_map.reserve(len(rows))
    batches = [rows[start : start + EMBED_BATCH] for start in range(0, len(rows), EMBED_BATCH)]
    for batch in progress(batches, f"embedding {len(rows)} keyframes", minimum=2) if not args.quiet else batches:
        embeddings = embedder.embed_batch([read_image(images[row]) for row in batch])
        keyframe_map.add_many(
            [images[row].name for row in batch],
            [float(trajectory.timestamps[row]) for row in batch],
            poses[batch],
            embeddings,
            [os.path.relpath(images[row].resolve(), out) for row in batch],
        )  # fmt: skip
    keyframe_map.save(out)
    if not args.quiet:
        print(f"{len(rows)} keyframes of {len(images)} frames (LSR {args.lsr:g} m, index {keyframe_map.index_kind}) "
              f"-> {args.out} [{time.perf_counter() - started:.1f} s]", file=sys.stderr)  # fmt: skip
    return 0
