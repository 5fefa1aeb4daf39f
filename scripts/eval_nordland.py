#!/usr/bin/env python
"""Evaluate an exported Siamese model on Nordland summer against winter (real data).

Builds the pairs with the data-tools converter (``vloc-data convert nordland``: one
positive = same file name in summer and winter, one negative >= 50 places away per place)
unless ``--pairs`` points at an existing pairs CSV, embeds every image once with the
torch-free runtime, and reports the pair metrics (at the model's own validation threshold
and at the best threshold on these pairs, which is optimistic) plus retrieval Recall@1:
each summer image's nearest winter image is correct within ``--tolerance`` places.

    vloc-export ckpt_path=outputs/siamese/quickstart/<time>/checkpoints/best.ckpt
    python scripts/eval_nordland.py --model outputs/siamese/quickstart/<time>/quickstart.onnx
    python scripts/eval_nordland.py --model m.onnx --pairs datasets/nordland_pairs/test.csv   # a held-out split

Nordland images are 64x32; they are resized to the model's input size exactly as the
runtime does for any frame.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]


def default_nordland() -> Path:
    shared = Path(os.environ.get("VLOC_SHARED_DATA", REPO.parent / "shared" / "data"))
    return shared / "nordland_tiny_64x32"


def embed_images(embedder, paths: list[Path], batch_size: int = 64) -> dict[Path, np.ndarray]:
    from vloc_runtime.progress import progress

    embeddings: dict[Path, np.ndarray] = {}
    batches = [paths[i : i + batch_size] for i in range(0, len(paths), batch_size)]
    for batch in progress(batches, "embedding", minimum=1):
        images = []
        for path in batch:
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                raise SystemExit(f"eval_nordland: error: {path}: cannot decode image")
            images.append(image)
        for path, embedding in zip(batch, embedder.embed_batch(images)):
            embeddings[path] = embedding
    return embeddings


def recall_at_1(embedder, source: Path, embeddings: dict[Path, np.ndarray], tolerance: int) -> dict[str, float]:
    """Summer queries against the winter database, by sorted file-name index."""
    names = sorted(p.name for p in (source / "summer").iterdir() if p.suffix == ".png")
    summer = [source.joinpath("summer", n).resolve() for n in names]
    winter = [source.joinpath("winter", n).resolve() for n in names]
    if not all(p in embeddings for p in summer + winter):
        return {}
    queries = np.stack([embeddings[p] for p in summer]).astype(np.float64)
    database = np.stack([embeddings[p] for p in winter]).astype(np.float64)
    if embedder.distance in ("l2_euclidean", "cosine"):
        queries /= np.maximum(np.linalg.norm(queries, axis=1, keepdims=True), 1e-12)
        database /= np.maximum(np.linalg.norm(database, axis=1, keepdims=True), 1e-12)
    # One matrix product instead of a scan per query; the ranking is the same for every
    # distance here (squared Euclidean, and 1 - cosine on unit vectors, are monotone in it).
    squared = (queries**2).sum(1)[:, None] + (database**2).sum(1)[None, :] - 2.0 * queries @ database.T
    best = np.argmin(squared, axis=1)
    hits = np.abs(best - np.arange(len(summer))) <= tolerance
    return {"recall_at_1": float(hits.mean()), "recall_at_1_tolerance_places": tolerance, "queries": len(summer)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, type=Path, help="exported Siamese ONNX file")
    parser.add_argument("--nordland", type=Path, default=default_nordland(), help="folder with summer/ and winter/ (default ../shared/data/nordland_tiny_64x32)")
    parser.add_argument("--pairs", type=Path, default=None, help="an existing pairs CSV to score instead of converting all of Nordland")
    parser.add_argument("--tolerance", type=int, default=2, help="Recall@1: a match within this many places counts (default 2)")
    parser.add_argument("--no-retrieval", action="store_true", help="skip Recall@1 (all-pairs search over 3576 x 3576)")
    parser.add_argument("--out", type=Path, default=None, help="write the JSON here as well as to stdout")
    args = parser.parse_args(argv)

    from vloc_runtime.embedding import SiameseEmbedder
    from vloc_runtime.formats import FormatError
    from vloc_runtime.subcommands import CommandError

    from vloc_train.data.formats.pairs import read_pairs_csv
    from vloc_train.metrics.pairs import evaluate_pairs

    try:
        embedder = SiameseEmbedder(args.model)
        with tempfile.TemporaryDirectory() as scratch:
            pairs_csv = args.pairs
            if pairs_csv is None:
                from vloc_train.data.convert import nordland_to_pairs

                nordland_to_pairs(args.nordland, Path(scratch))
                pairs_csv = Path(scratch) / "pairs.csv"
            records = read_pairs_csv(pairs_csv)
        paths = sorted({p for r in records for p in (r.image_a, r.image_b)})
        if not args.no_retrieval and args.pairs is None:
            paths = sorted(set(paths) | {p.resolve() for side in ("summer", "winter") for p in (args.nordland / side).glob("*.png")})
        embeddings = embed_images(embedder, paths)
    except (CommandError, FormatError, FileNotFoundError) as error:
        print(f"eval_nordland: error: {error}", file=sys.stderr)
        return 2
    labels = np.array([r.label for r in records])
    distances = np.array([embedder.distance_between(embeddings[r.image_a], embeddings[r.image_b]) for r in records])
    at_model = evaluate_pairs(labels, distances, embedder.distance_threshold)
    best = evaluate_pairs(labels, distances)
    result = {
        "model": str(args.model),
        "pairs": int(labels.size),
        "positives": int(labels.sum()),
        "at_model_threshold": at_model.metrics,
        "at_best_threshold_on_these_pairs": best.metrics,
        "confusion_at_model_threshold": at_model.confusion.tolist(),
    }
    if not args.no_retrieval and args.pairs is None:
        result.update(recall_at_1(embedder, args.nordland, embeddings, args.tolerance))
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
