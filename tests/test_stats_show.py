"""``vloc-data stats`` counts what the builders put in; ``vloc-data show`` draws every kind."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from formats_builders import (
    make_coco_set,
    make_pairs_set,
    make_segmentation_set,
    make_voc_set,
    make_yolo_pose_set,
)

from vloc_train.cli.data import main as vloc_data
from vloc_train.data.formats.masks import read_mask
from vloc_train.data.samples import load_collections
from vloc_train.data.show import contact_sheet
from vloc_train.data.stats import dataset_stats


def test_detection_stats(tmp_path: Path) -> None:
    (result,) = dataset_stats(make_yolo_pose_set(tmp_path))
    train, val = result["splits"]["train"], result["splits"]["val"]
    # Builder: image i of a split has 1 + i % 2 objects; the first of class i % 3, the second (i + 1) % 3.
    assert train["images"] == 3 and train["objects"] == 4
    assert train["class_counts"] == {"m0": 1, "m1": 1, "m2": 2}  # image 0: m0; image 1: m1, m2; image 2: m2
    assert val["class_counts"] == train["class_counts"]
    # Boxes 0.2 x 0.25 and 0.1 x 0.2 of a 64 x 48 image: sqrt(area) 12.8 px and 5.54 px.
    assert train["box_size_px_histogram"]["8-16"] == 3 and train["box_size_px_histogram"]["0-8"] == 1
    assert train["coco_size"] == {"small": 4, "medium": 0, "large": 0}
    assert train["keypoint_visibility"] == {"2": 20}


def test_coco_and_voc_stats(tmp_path: Path) -> None:
    (coco,) = dataset_stats(make_coco_set(tmp_path / "c"))
    assert coco["splits"]["all"]["class_counts"] == {"car": 2}
    assert coco["splits"]["all"]["box_side_px"]["median"] == np.sqrt(200)
    (voc,) = dataset_stats(make_voc_set(tmp_path / "v"))
    assert voc["splits"]["train"]["class_counts"] == {"car": 2, "person": 0}


def test_segmentation_stats_match_bincount(tmp_path: Path) -> None:
    yaml_path = make_segmentation_set(tmp_path)
    (result,) = dataset_stats(yaml_path)
    counts = np.zeros(256)
    for path in sorted((tmp_path / "masks" / "train").glob("*.png")):
        counts += np.bincount(read_mask(path).ravel(), minlength=256)
    shares = result["splits"]["train"]["class_pixel_fraction"]
    assert shares["road"] == counts[0] / counts.sum() and shares["roof"] == counts[2] / counts.sum()
    assert result["splits"]["train"]["ignored_pixel_fraction"] == counts[255] / counts.sum()


def test_pair_stats_and_cli_json(tmp_path: Path) -> None:
    make_pairs_set(tmp_path / "p")
    assert vloc_data(["stats", str(tmp_path / "p"), "--json", str(tmp_path / "s.json")]) == 0
    (result,) = json.loads((tmp_path / "s.json").read_text())
    train = result["splits"]["train"]
    assert (train["pairs"], train["positives"], train["negatives"], train["unique_images"]) == (8, 4, 4, 8)
    assert train["distance_m"] == {
        "positives": {"min": 0.0, "mean": 0.0, "max": 0.0},
        "negatives": {"min": 50.0, "mean": 50.0, "max": 50.0},
    }


def test_contact_sheets_draw_labels(tmp_path: Path) -> None:
    builders = {
        "yolo": make_yolo_pose_set,
        "pairs": make_pairs_set,
        "segmentation": make_segmentation_set,
        "coco": make_coco_set,
    }
    for name, builder in builders.items():
        (collection,) = load_collections(builder(tmp_path / name))
        sheet = contact_sheet(collection, count=4, columns=2, tile_size=(128, 96), seed=0)
        rows = 2 if sum(len(v) for v in collection.splits.values()) > 2 else 1  # the COCO set has 2 images
        assert sheet.shape == (rows * (96 + 4) + 4, 2 * (128 + 4) + 4, 3), name
    # Pairs: the bar under a positive is green, under a negative red (BGR).
    (pairs,) = load_collections(tmp_path / "pairs")
    pairs.splits = {
        "one": [s for s in pairs.splits["train"] if s.label == 1][:1]
        + [s for s in pairs.splits["train"] if s.label == 0][:1]
    }
    sheet = contact_sheet(pairs, count=2, columns=2, tile_size=(128, 96))
    positive_bar, negative_bar = sheet[4 + 90, 4 + 120], sheet[4 + 90, 4 + 132 + 120]
    assert positive_bar[1] > 100 > positive_bar[2] and negative_bar[2] > 100 > negative_bar[1]


def test_show_cli_writes_png_with_box_colours(tmp_path: Path) -> None:
    yaml_path = make_yolo_pose_set(tmp_path / "y")
    out = tmp_path / "sheet.png"
    assert (
        vloc_data(
            ["show", str(yaml_path), "--out", str(out), "--count", "2", "--tile", "64x48", "--split", "train"]
        )
        == 0
    )
    sheet = cv2.imread(str(out))
    assert sheet is not None and sheet.shape[:2] == (48 + 8, 2 * (64 + 4) + 4)
    # Keypoints are drawn in yellow (BGR 0, 255, 255), which noise images almost never contain exactly.
    assert np.sum(np.all(sheet == (0, 255, 255), axis=-1)) > 5
    assert vloc_data(["show", str(yaml_path), "--out", str(out), "--split", "test"]) == 2


def test_sequences_have_stats_and_sheets(tmp_path: Path) -> None:
    from formats_builders import noise_image
    from vloc_runtime.formats import Trajectory, write_tum

    folder = tmp_path / "loop" / "learning"
    (folder / "images").mkdir(parents=True)
    for index in range(3):
        cv2.imwrite(str(folder / "images" / f"{index:06d}.png"), noise_image(index))
    write_tum(folder / "poses.txt", Trajectory.from_matrices(range(3), np.tile(np.eye(4), (3, 1, 1))))
    (result,) = dataset_stats(tmp_path)
    assert result["kind"] == "sequence" and result["splits"] == {"loop/learning": {"images": 3}}
    assert vloc_data(["show", str(tmp_path), "--out", str(tmp_path / "s.png"), "--tile", "64x48"]) == 0
    assert cv2.imread(str(tmp_path / "s.png")).shape == (48 + 8, 3 * (64 + 4) + 4, 3)
