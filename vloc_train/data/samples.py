"""One view over every dataset format: what stats and show need from a sample.

:func:`load_collection` turns whatever ``vloc-data validate`` understands into
:class:`DetectionSample`, :class:`MaskSample` or :class:`PairSample` lists, per split.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from vloc_runtime.formats import FormatError
from vloc_runtime.images import list_images

from vloc_train.data.formats.coco import find_coco_image, read_coco_json
from vloc_train.data.formats.masks import read_segmentation_dataset
from vloc_train.data.formats.pairs import read_pairs_csv
from vloc_train.data.formats.voc import find_voc_image, read_voc_xml, voc_splits
from vloc_train.data.formats.yolo import label_path_for, read_yolo_dataset, read_yolo_labels
from vloc_train.data.validate import detect_targets


@dataclass
class DetectionSample:
    """Boxes in pixels (x0 y0 x1 y1) when the image size is known, else normalised (``normalised``)."""

    image: Path
    classes: np.ndarray
    boxes: np.ndarray
    keypoints: np.ndarray | None = None  # (N, K, D), same units as boxes
    normalised: bool = False


@dataclass
class MaskSample:
    """``boxes``: normalised YOLO rows (N, 5) of a multi-task set's object labels, if any."""

    image: Path
    mask: Path
    boxes: np.ndarray | None = None


@dataclass
class PairSample:
    image_a: Path
    image_b: Path
    label: int
    extras: dict[str, str] = field(default_factory=dict)


@dataclass
class Collection:
    kind: str  # "detection", "segmentation", "pairs" or "sequence" (frames without labels)
    source: Path
    names: list[str] = field(default_factory=list)
    splits: dict[str, list] = field(default_factory=dict)
    ignore_index: int | None = None
    palette: list[list[int]] | None = None
    box_names: list[str] = field(default_factory=list)


def _yolo(path: Path) -> Collection:
    dataset = read_yolo_dataset(path)
    collection = Collection("detection", path, dataset.names)
    for split in dataset.splits:
        samples = []
        for image in dataset.images(split):
            label = label_path_for(image)
            rows = (
                read_yolo_labels(label, dataset.nc, dataset.kpt_shape)
                if label.is_file()
                else np.zeros((0, dataset.row_width), np.float32)
            )
            cx, cy, w, h = rows[:, 1], rows[:, 2], rows[:, 3], rows[:, 4]
            boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
            keypoints = rows[:, 5:].reshape(len(rows), *dataset.kpt_shape) if dataset.kpt_shape else None
            samples.append(DetectionSample(image, rows[:, 0].astype(int), boxes, keypoints, normalised=True))
        collection.splits[split] = samples
    return collection


def _coco(path: Path, image_dirs: list[Path]) -> Collection:
    data = read_coco_json(path)
    categories = sorted(data["categories"], key=lambda c: c["id"])
    index = {c["id"]: i for i, c in enumerate(categories)}
    by_image: dict = {image["id"]: [] for image in data["images"]}
    for annotation in data["annotations"]:
        by_image.setdefault(annotation["image_id"], []).append(annotation)
    samples = []
    for image in data["images"]:
        annotations = by_image.get(image["id"], [])
        boxes = np.array(
            [
                [a["bbox"][0], a["bbox"][1], a["bbox"][0] + a["bbox"][2], a["bbox"][1] + a["bbox"][3]]
                for a in annotations
            ]
        ).reshape(-1, 4)
        classes = np.array([index[a["category_id"]] for a in annotations], dtype=int)
        keypoints = None
        if annotations and all(a.get("keypoints") for a in annotations):
            keypoints = np.array([a["keypoints"] for a in annotations], dtype=np.float64).reshape(
                len(annotations), -1, 3
            )
        resolved = find_coco_image(path, image["file_name"], image_dirs) or path.parent / image["file_name"]
        samples.append(DetectionSample(resolved, classes, boxes, keypoints))
    split = path.stem if path.stem in ("train", "val", "test") else "all"
    return Collection("detection", path, [c["name"] for c in categories], {split: samples})


def _voc(path: Path, image_dirs: list[Path]) -> Collection:
    splits = {"all": [path]} if path.is_file() else voc_splits(path)
    classes_file = (path.parent if path.is_file() else path) / "classes.txt"
    names = (
        [n.strip() for n in classes_file.read_text().splitlines() if n.strip()]
        if classes_file.is_file()
        else []
    )
    collection = Collection("detection", path, names)
    for split, files in splits.items():
        samples = []
        for xml_path in files:
            annotation = read_voc_xml(xml_path)
            for obj in annotation.objects:
                if obj.name not in names:
                    names.append(obj.name)
            boxes = np.array([[o.xmin, o.ymin, o.xmax, o.ymax] for o in annotation.objects]).reshape(-1, 4)
            classes = np.array([names.index(o.name) for o in annotation.objects], dtype=int)
            image = find_voc_image(xml_path, annotation, image_dirs) or xml_path.with_name(
                annotation.filename
            )
            samples.append(DetectionSample(image, classes, boxes))
        collection.splits[split] = samples
    return collection


def _segmentation(path: Path) -> Collection:
    dataset = read_segmentation_dataset(path)
    collection = Collection(
        "segmentation", path, dataset.names, ignore_index=dataset.ignore_index, palette=dataset.palette
    )
    collection.box_names = dataset.box_names or []
    for split in dataset.splits:
        samples = []
        for image in dataset.images(split):
            boxes = None
            label = label_path_for(image)
            if dataset.box_names and label.is_file():
                boxes = read_yolo_labels(label, len(dataset.box_names))
            samples.append(MaskSample(image, dataset.mask_path_for(image), boxes))
        collection.splits[split] = samples
    return collection


def load_collections(
    path: str | os.PathLike, image_dirs: list[str | os.PathLike] | None = None
) -> list[Collection]:
    """Every dataset found at ``path`` (several for a folder holding, say, YOLO and VOC)."""
    path = Path(path)
    dirs = [Path(d) for d in image_dirs or []]
    collections: list[Collection] = []
    pairs: Collection | None = None
    sequences: Collection | None = None
    for kind, target in detect_targets(path):
        if kind == "pairs":
            if pairs is None:
                pairs = Collection("pairs", path)
                collections.append(pairs)
            pairs.splits[target.stem] = [
                PairSample(r.image_a, r.image_b, r.label, r.extras) for r in read_pairs_csv(target)
            ]
        elif kind == "yolo":
            collections.append(_yolo(target))
        elif kind == "segmentation":
            collections.append(_segmentation(target))
        elif kind == "coco":
            collections.append(_coco(target, dirs))
        elif kind == "voc":
            collections.append(_voc(target, dirs))
        elif kind == "sequence":
            if sequences is None:
                sequences = Collection("sequence", path)
                collections.append(sequences)
            frames = list_images(target / "images", required=False)
            empty = np.zeros((0, 4))
            name = target.relative_to(path).as_posix() if path.is_dir() else target.name
            sequences.splits[name] = [DetectionSample(frame, np.zeros(0, int), empty) for frame in frames]
    if not collections:
        raise FormatError(path, "nothing to load")
    if pairs is not None:
        order = {"train": 0, "val": 1, "test": 2}
        pairs.splits = dict(sorted(pairs.splits.items(), key=lambda item: (order.get(item[0], 3), item[0])))
    return collections
