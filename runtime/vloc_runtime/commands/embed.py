"""``vloc-runtime embed``: place embeddings of a folder of images with an exported Siamese branch.

Images are taken in sorted file-name order and embedded in batches exactly as
``vloc-runtime loop`` embeds frames (same preprocessing, same network). Three files are
written, each atomically:

- ``--out`` (``.npy``): float32 array (N, D), row i = the i-th image;
- ``--index`` (default: ``--out`` with ``.csv``): ``row,image``, the image path of each row;
- the same name with ``.json``: the model and what a consumer needs to compare rows
  (``embedding_dim``, ``distance``, ``distance_threshold``, ``input_size``, ``images``).

Compare rows with :func:`vloc_runtime.embedding.embedding_distance` under the model's
``distance`` (small = same place).

Examples::

    vloc-runtime embed --model siamese.onnx --images flight_small/loop/learning/images --out map.npy
    vloc-runtime embed --model m.onnx --images queries/ --out queries.npy --index queries_index.csv --batch-size 16
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from vloc_runtime.formats import FormatError, atomic_write_bytes, atomic_write_text
from vloc_runtime.images import list_images
from vloc_runtime.subcommands import CommandError

INDEX_COLUMNS = ("row", "image")


def read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FormatError(path, "cannot decode image (corrupt or not an image)")
    return image


def embed_images(embedder, paths: Sequence[Path], batch_size: int = 32, label: str = "embedding", show_progress: bool = True) -> np.ndarray:
    """(N, D) float32 embeddings of ``paths`` in order, ``batch_size`` images per onnxruntime call."""
    if batch_size < 1:
        raise CommandError(f"--batch-size must be at least 1, got {batch_size}")
    rows: list[np.ndarray] = []
    show = show_progress and sys.stderr.isatty()
    for start in range(0, len(paths), batch_size):
        batch = paths[start : start + batch_size]
        rows.append(embedder.embed_batch([read_image(path) for path in batch]))
        if show:
            done = start + len(batch)
            print(f"\r{label}: {done}/{len(paths)}", end="" if done < len(paths) else "\n", file=sys.stderr, flush=True)
    if not rows:
        return np.zeros((0, embedder.embedding_dim), dtype=np.float32)
    embeddings = np.concatenate(rows).astype(np.float32, copy=False)
    if embeddings.shape != (len(paths), embedder.embedding_dim):
        raise CommandError(f"{embedder.model_path}: output shape {embeddings.shape} for {len(paths)} images, expected (N, {embedder.embedding_dim})")
    return embeddings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument("--model", required=True, type=Path, help="exported Siamese branch (vloc-export of a siamese run)")
    parser.add_argument("--images", required=True, type=Path, help="folder of images, embedded in sorted file-name order")
    parser.add_argument("--out", required=True, type=Path, help="embeddings to write (.npy, float32 N x D)")
    parser.add_argument("--index", type=Path, default=None, help="row,image CSV to write (default: --out with .csv)")
    parser.add_argument("--glob", default="*", help="only images matching this pattern (default: all)")
    parser.add_argument("--batch-size", type=int, default=32, help="images per onnxruntime call (default 32)")
    parser.add_argument("--quiet", action="store_true", help="no progress or summary on stderr")


def run(args: argparse.Namespace) -> int:
    from vloc_runtime.embedding import SiameseEmbedder

    if args.out.suffix != ".npy":
        raise CommandError(f"--out {args.out}: embeddings are written as .npy; give a file name ending in .npy")
    index_path = args.index if args.index is not None else args.out.with_suffix(".csv")
    info_path = args.out.with_suffix(".json")
    if len({args.out.resolve(), index_path.resolve(), info_path.resolve()}) != 3:
        raise CommandError(f"--index {index_path} would overwrite another output ({args.out}, {info_path})")
    embedder = SiameseEmbedder(args.model)
    paths = list_images(args.images, args.glob)
    embeddings = embed_images(embedder, paths, args.batch_size, "embedding", not args.quiet)

    buffer = io.BytesIO()
    np.save(buffer, embeddings, allow_pickle=False)
    index = io.StringIO()
    writer = csv.writer(index, lineterminator="\n")
    writer.writerow(INDEX_COLUMNS)
    writer.writerows((row, str(path)) for row, path in enumerate(paths))
    threshold = embedder.distance_threshold
    info = {
        "model": str(args.model),
        "images": str(args.images),
        "count": len(paths),
        "embedding_dim": embedder.embedding_dim,
        "distance": embedder.distance,
        "distance_threshold": threshold if math.isfinite(threshold) else None,
        "input_size": list(embedder.input_size),
        "index": str(index_path),
    }
    atomic_write_bytes(args.out, buffer.getvalue())
    atomic_write_text(index_path, index.getvalue())
    atomic_write_text(info_path, json.dumps(info, indent=2) + "\n")
    if not args.quiet:
        print(f"{len(paths)} images of {args.images} -> {args.out} ({embeddings.shape[0]} x {embeddings.shape[1]} float32), "
              f"index {index_path}, model info {info_path}", file=sys.stderr)  # fmt: skip
    return 0
