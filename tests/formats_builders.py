"""Tiny datasets in every supported format, built with the project's own writers, for tests."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from vloc_train.data.formats.coco import write_coco_json
from vloc_train.data.formats.masks import write_mask, write_segmentation_dataset_yaml
from vloc_train.data.formats.pairs import write_pairs_csv
from vloc_train.data.formats.voc import VocAnnotation, VocObject, write_voc_xml
from vloc_train.data.formats.yolo import write_yolo_dataset_yaml, write_yolo_labels

MARKER_NAMES = ["m0", "m1", "m2"]


def noise_image(seed: int, height: int = 48, width: int = 64) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def marker_label(cls: int, cx: float, cy: float, w: float, h: float) -> list[float]:
    """A YOLO pose row: box, then 4 corners (clockwise from top-left) and the centre, all visible."""
    corners = [
        (cx - w / 2, cy - h / 2),
        (cx + w / 2, cy - h / 2),
        (cx + w / 2, cy + h / 2),
        (cx - w / 2, cy + h / 2),
        (cx, cy),
    ]
    return [cls, cx, cy, w, h, *[v for x, y in corners for v in (x, y, 2)]]


def make_yolo_pose_set(root: Path, per_split: int = 3) -> Path:
    """A 3-class marker set with 5 keypoints per object, splits train and val; returns the YAML."""
    for split_index, split in enumerate(("train", "val")):
        for index in range(per_split):
            seed = split_index * 100 + index
            image_path = root / "images" / split / f"{index:04d}.png"
            image_path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(image_path), noise_image(seed))
            rows = [
                marker_label(index % 3, 0.3 + 0.1 * index, 0.4, 0.2, 0.25),
                marker_label((index + 1) % 3, 0.7, 0.6, 0.1, 0.2),
            ]
            write_yolo_labels(
                root / "labels" / split / f"{index:04d}.txt",
                np.array(rows[: 1 + index % 2], dtype=np.float32),
            )
    yaml_path = root / "dataset.yaml"
    write_yolo_dataset_yaml(
        yaml_path, MARKER_NAMES, {"train": "images/train", "val": "images/val"}, kpt_shape=[5, 3]
    )
    return yaml_path


def make_pairs_set(root: Path, places: int = 4) -> Path:
    """Summer/winter images of a few places; train.csv with one positive and one negative per place."""
    (root / "images").mkdir(parents=True, exist_ok=True)
    for place in range(places):
        for season in ("summer", "winter"):
            cv2.imwrite(
                str(root / "images" / f"{place:03d}_{season}.png"),
                noise_image(place * 2 + (season == "winter"), 32, 32),
            )
    rows = []
    for place in range(places):
        rows.append(
            {
                "image_a": f"images/{place:03d}_summer.png",
                "image_b": f"images/{place:03d}_winter.png",
                "label": 1,
                "distance_m": 0,
            }
        )
        other = (place + 2) % places
        rows.append(
            {
                "image_a": f"images/{place:03d}_summer.png",
                "image_b": f"images/{other:03d}_winter.png",
                "label": 0,
                "distance_m": 50,
            }
        )
    write_pairs_csv(root / "train.csv", rows, ["distance_m"])
    return root / "train.csv"


SEG_NAMES = ["road", "grass", "roof"]


def make_segmentation_set(root: Path, count: int = 3) -> Path:
    for index in range(count):
        image_path = root / "images" / "train" / f"{index:03d}.png"
        image_path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(image_path), noise_image(index))
        mask = np.random.default_rng(index).integers(0, 3, (48, 64), dtype=np.uint8)
        mask[:4] = 255
        write_mask(root / "masks" / "train" / f"{index:03d}.png", mask)
    yaml_path = root / "dataset.yaml"
    write_segmentation_dataset_yaml(yaml_path, SEG_NAMES, {"train": "images/train"}, ignore_index=255)
    return yaml_path


def make_coco_set(root: Path) -> Path:
    (root / "images").mkdir(parents=True, exist_ok=True)
    images, annotations = [], []
    for index in range(2):
        cv2.imwrite(str(root / "images" / f"{index}.png"), noise_image(index))
        images.append({"id": index + 1, "file_name": f"{index}.png", "width": 64, "height": 48})
        annotations.append(
            {
                "id": index + 1,
                "image_id": index + 1,
                "category_id": 1,
                "bbox": [10, 5, 20, 10],
                "area": 200,
                "iscrowd": 0,
            }
        )
    path = root / "instances.json"
    write_coco_json(
        path, {"images": images, "annotations": annotations, "categories": [{"id": 1, "name": "car"}]}
    )
    return path


def make_voc_set(root: Path) -> Path:
    (root / "images").mkdir(parents=True, exist_ok=True)
    for index in range(2):
        cv2.imwrite(str(root / "images" / f"{index}.png"), noise_image(index))
        objects = [VocObject("car", 10, 5, 30.5, 15)]
        write_voc_xml(
            root / "voc" / "train" / f"{index}.xml",
            VocAnnotation(f"{index}.png", 64, 48, 3, objects, path=f"../../images/{index}.png"),
        )
    (root / "voc" / "classes.txt").write_text("car\nperson\n")
    return root / "voc"
