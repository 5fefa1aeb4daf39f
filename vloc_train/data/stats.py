"""Dataset statistics: class counts, box sizes, mask class frequencies and pair balance.

:func:`dataset_stats` returns plain dicts (JSON-ready); :func:`print_stats` renders them
as rich tables. Box sizes are binned by the square root of the box area in pixels, with
COCO's small (< 32 px), medium (< 96 px) and large counts alongside.
"""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from PIL import Image

from vloc_train.data.formats.images import decode_image
from vloc_train.data.samples import Collection, DetectionSample, MaskSample, PairSample, load_collections

SIZE_BINS = [0, 8, 16, 32, 64, 128, 256, 512, float("inf")]


def _bin_label(low: float, high: float) -> str:
    return f"{int(low)}-{int(high)}" if high != float("inf") else f">={int(low)}"


def _image_size(path: Path) -> tuple[int, int] | None:
    try:
        with Image.open(path) as image:
            return image.size
    except (OSError, ValueError):
        return None


def detection_stats(samples: list[DetectionSample], names: list[str]) -> dict[str, Any]:
    counts: Counter = Counter()
    sides: list[float] = []
    empty = 0
    visibility: Counter = Counter()
    for sample in samples:
        counts.update(int(c) for c in sample.classes)
        empty += len(sample.classes) == 0
        boxes = sample.boxes.astype(np.float64)
        if sample.normalised and len(boxes):
            size = _image_size(sample.image)
            if size is None:
                continue
            boxes = boxes * [size[0], size[1], size[0], size[1]]
        sides.extend(
            np.sqrt(np.clip((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]), 0, None)).tolist()
        )
        if sample.keypoints is not None and sample.keypoints.shape[-1] == 3:
            visibility.update(int(v) for v in sample.keypoints[..., 2].ravel())
    histogram, _ = np.histogram(sides, bins=SIZE_BINS)
    sides_array = np.asarray(sides)
    result: dict[str, Any] = {
        "images": len(samples),
        "objects": int(sum(counts.values())),
        "images_without_objects": int(empty),
        "class_counts": {
            names[i] if i < len(names) else str(i): int(counts.get(i, 0))
            for i in range(max(len(names), max(counts, default=-1) + 1))
        },
        "box_size_px_histogram": {
            _bin_label(lo, hi): int(n) for lo, hi, n in zip(SIZE_BINS[:-1], SIZE_BINS[1:], histogram)
        },
        "coco_size": {
            "small": int((sides_array < 32).sum()),
            "medium": int(((sides_array >= 32) & (sides_array < 96)).sum()),
            "large": int((sides_array >= 96).sum()),
        },
    }
    if len(sides_array):
        result["box_side_px"] = {
            "min": float(sides_array.min()),
            "median": float(np.median(sides_array)),
            "max": float(sides_array.max()),
        }
    if visibility:
        result["keypoint_visibility"] = {str(k): int(v) for k, v in sorted(visibility.items())}
    return result


def segmentation_stats(
    samples: list[MaskSample], names: list[str], ignore_index: int | None
) -> dict[str, Any]:
    totals = np.zeros(65536, dtype=np.int64)
    sizes: Counter = Counter()
    for sample in samples:
        mask, problem = decode_image(sample.mask, cv2.IMREAD_UNCHANGED)
        if problem or mask.ndim != 2:
            continue
        sizes[f"{mask.shape[1]}x{mask.shape[0]}"] += 1
        counts = np.bincount(mask.ravel(), minlength=1)
        totals[: len(counts)] += counts
    pixels = max(int(totals.sum()), 1)
    result: dict[str, Any] = {
        "images": len(samples),
        "mask_sizes": dict(sizes),
        "class_pixel_fraction": {name: float(totals[i] / pixels) for i, name in enumerate(names)},
        "classes_present": int(sum(totals[i] > 0 for i in range(len(names)))),
    }
    if ignore_index is not None:
        result["ignored_pixel_fraction"] = float(totals[ignore_index] / pixels)
    return result


def pairs_stats(samples: list[PairSample]) -> dict[str, Any]:
    positives = sum(s.label == 1 for s in samples)
    images = {p for s in samples for p in (s.image_a, s.image_b)}
    result: dict[str, Any] = {
        "pairs": len(samples),
        "positives": int(positives),
        "negatives": int(len(samples) - positives),
        "positive_fraction": float(positives / len(samples)) if samples else 0.0,
        "unique_images": len(images),
    }
    for column in ("distance_m", "yaw_deg", "place_gap"):
        for label, key in ((1, "positives"), (0, "negatives")):
            values = [
                float(s.extras[column])
                for s in samples
                if s.label == label and s.extras.get(column, "") not in ("",)
            ]
            if values:
                result.setdefault(column, {})[key] = {
                    "min": min(values),
                    "mean": float(np.mean(values)),
                    "max": max(values),
                }
    conditions = Counter(
        (s.extras.get("condition_a", ""), s.extras.get("condition_b", ""))
        for s in samples
        if "condition_a" in s.extras
    )
    if conditions:
        result["condition_pairs"] = {f"{a}/{b}": n for (a, b), n in conditions.most_common(10)}
    return result


def collection_stats(collection: Collection) -> dict[str, Any]:
    splits: dict[str, Any] = {}
    for split, samples in collection.splits.items():
        if collection.kind == "sequence":
            splits[split] = {"images": len(samples)}
        elif collection.kind == "detection":
            splits[split] = detection_stats(samples, collection.names)
        elif collection.kind == "segmentation":
            splits[split] = segmentation_stats(samples, collection.names, collection.ignore_index)
        else:
            splits[split] = pairs_stats(samples)
    return {
        "kind": collection.kind,
        "source": str(collection.source),
        "names": collection.names,
        "splits": splits,
    }


def dataset_stats(
    path: str | os.PathLike, image_dirs: list[str | os.PathLike] | None = None
) -> list[dict[str, Any]]:
    """Statistics of every dataset found at ``path`` (see :func:`load_collections`)."""
    return [collection_stats(c) for c in load_collections(path, image_dirs)]


def print_stats(results: list[dict[str, Any]], console: Any = None) -> None:
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    for result in results:
        splits = result["splits"]
        title = f"{result['kind']}: {result['source']}"
        if result["kind"] == "sequence":
            table = Table(title=title)
            table.add_column("sequence")
            table.add_column("frames", justify="right")
            for split, s in splits.items():
                table.add_row(split, str(s["images"]))
            console.print(table)
            continue
        if result["kind"] == "pairs":
            table = Table(title=title)
            for column in ("split", "pairs", "positives", "negatives", "positive share", "images"):
                table.add_column(column, justify="right" if column != "split" else "left")
            for split, s in splits.items():
                table.add_row(
                    split,
                    str(s["pairs"]),
                    str(s["positives"]),
                    str(s["negatives"]),
                    f"{s['positive_fraction']:.1%}",
                    str(s["unique_images"]),
                )
            console.print(table)
            continue
        key = "class_counts" if result["kind"] == "detection" else "class_pixel_fraction"
        table = Table(title=f"{title} ({'objects' if key == 'class_counts' else 'pixel share'} per class)")
        table.add_column("class")
        for split in splits:
            table.add_column(split, justify="right")
        for name in result["names"]:
            cells = [
                str(s[key].get(name, 0)) if key == "class_counts" else f"{s[key].get(name, 0.0):.2%}"
                for s in splits.values()
            ]
            table.add_row(name, *cells)
        totals = [
            f"{s['images']} images" + (f", {s['objects']} objects" if "objects" in s else "")
            for s in splits.values()
        ]
        table.add_row("[bold]total", *totals)
        console.print(table)
        if result["kind"] == "detection":
            sizes = Table(title="box size (sqrt of area, px)")
            sizes.add_column("bin")
            for split in splits:
                sizes.add_column(split, justify="right")
            for label in next(iter(splits.values()))["box_size_px_histogram"]:
                sizes.add_row(label, *[str(s["box_size_px_histogram"][label]) for s in splits.values()])
            console.print(sizes)
