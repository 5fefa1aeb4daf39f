"""``vloc-data convert``: lossless YOLO <-> VOC / COCO round trips and the real-set importers."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from formats_builders import make_yolo_pose_set
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from vloc_train.cli.data import main as vloc_data
from vloc_train.data.convert import (
    assign_blocks,
    camvid_to_segmentation,
    coco_to_yolo,
    dota_to_detection,
    nordland_to_pairs,
    parse_split_fractions,
    read_dota_labels,
    read_labels_for_comparison,
    voc_to_yolo,
    yolo_to_coco,
    yolo_to_voc,
)
from vloc_train.data.formats.masks import read_mask, read_segmentation_dataset
from vloc_train.data.formats.pairs import read_pairs_csv
from vloc_train.data.validate import validate

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("VLOC_SHARED_DATA", REPO.parent / "shared" / "data"))


def shared(name: str) -> Path:
    path = SHARED / name
    if not path.is_dir():
        pytest.skip(f"shared real data {path} not available")
    return path


def assert_same_labels(first: Path, second: Path) -> None:
    a, b = read_labels_for_comparison(first), read_labels_for_comparison(second)
    assert sorted(a) == sorted(b)
    for key in a:
        assert a[key].shape == b[key].shape, key
        np.testing.assert_allclose(a[key], b[key], atol=2e-6, err_msg=key)


def test_yolo_voc_round_trip_keeps_boxes_and_keypoints(tmp_path: Path) -> None:
    source = make_yolo_pose_set(tmp_path / "yolo")
    (tmp_path / "yolo" / "labels" / "val" / "0001.txt").write_text("")  # an image without objects
    yolo_to_voc(source, tmp_path / "voc")
    assert validate(tmp_path / "voc", progress=False).ok
    assert (tmp_path / "voc" / "classes.txt").read_text().split() == ["m0", "m1", "m2"]
    summary = voc_to_yolo(tmp_path / "voc", tmp_path / "back")
    assert summary.counts["images"] == 6
    assert validate(tmp_path / "back", progress=False).ok
    assert_same_labels(source, tmp_path / "back" / "dataset.yaml")


def test_yolo_coco_round_trip_and_pycocotools(tmp_path: Path) -> None:
    source = make_yolo_pose_set(tmp_path / "yolo")
    yolo_to_coco(source, tmp_path / "coco")
    coco = COCO(str(tmp_path / "coco" / "train.json"))
    assert len(coco.getImgIds()) == 3 and len(coco.getAnnIds()) == 4
    assert [c["name"] for c in coco.loadCats(coco.getCatIds())] == ["m0", "m1", "m2"]
    # Independent arithmetic: the first label of image 0000 is class 0 at (0.3, 0.4), 0.2 x 0.25 of a 64x48 image.
    first = coco.loadAnns(coco.getAnnIds(imgIds=[1]))[0]
    np.testing.assert_allclose(
        first["bbox"], [(0.3 - 0.1) * 64, (0.4 - 0.125) * 48, 0.2 * 64, 0.25 * 48], atol=1e-3
    )
    assert first["category_id"] == 1 and first["num_keypoints"] == 5
    np.testing.assert_allclose(first["keypoints"][:3], [0.2 * 64, 0.275 * 48, 2], atol=1e-3)
    # Ground truth scored against itself through COCOeval is perfect only if boxes, ids and areas agree.
    detections = [{**a, "score": 1.0} for a in coco.loadAnns(coco.getAnnIds())]
    evaluator = COCOeval(coco, coco.loadRes(detections), "bbox")
    evaluator.evaluate(), evaluator.accumulate()
    evaluator.summarize()
    assert evaluator.stats[0] == pytest.approx(1.0)
    (tmp_path / "yolo" / "labels" / "val" / "0001.txt").write_text("")  # an image without objects
    yolo_to_coco(source, tmp_path / "coco")
    coco_to_yolo([tmp_path / "coco" / "train.json", tmp_path / "coco" / "val.json"], tmp_path / "back")
    assert validate(tmp_path / "back", progress=False).ok
    assert_same_labels(source, tmp_path / "back" / "dataset.yaml")


def test_split_helpers() -> None:
    assert parse_split_fractions("0.8") == pytest.approx((0.8, 0.1, 0.1))
    assert parse_split_fractions("0.7,0.1,0.2") == pytest.approx((0.7, 0.1, 0.2))
    with pytest.raises(ValueError, match="summing to 1"):
        parse_split_fractions("0.7,0.1")
    names = assign_blocks(1000, (0.8, 0.1, 0.1), 100, seed=3)
    assert names == assign_blocks(1000, (0.8, 0.1, 0.1), 100, seed=3)
    assert [names.count(s) for s in ("train", "val", "test")] == [800, 100, 100]
    assert all(len(set(names[i : i + 100])) == 1 for i in range(0, 1000, 100))


def test_cli_converts_and_validates(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = make_yolo_pose_set(tmp_path / "yolo")
    assert vloc_data(["convert", "yolo-coco", str(source), "--out", str(tmp_path / "coco")]) == 0
    assert "OK" in capsys.readouterr().out
    assert vloc_data(["convert", "voc-yolo", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")]) == 2


def test_nordland_pairs(tmp_path: Path) -> None:
    source = shared("nordland_tiny_64x32")
    summary = nordland_to_pairs(
        source, tmp_path / "a", split="0.6,0.2,0.2", min_gap=20, block=50, max_places=500
    )
    nordland_to_pairs(source, tmp_path / "b", split="0.6,0.2,0.2", min_gap=20, block=50, max_places=500)
    for name in ("train.csv", "val.csv", "test.csv"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()  # deterministic
    places_by_split = {}
    for name in ("train", "val", "test"):
        records = read_pairs_csv(tmp_path / "a" / f"{name}.csv")
        positives = [r for r in records if r.label == 1]
        negatives = [r for r in records if r.label == 0]
        assert len(positives) == len(negatives) > 0  # balanced
        assert all(r.image_a.name == r.image_b.name and r.image_a.parent.name == "summer" for r in positives)
        assert all(r.image_a.name != r.image_b.name and int(r.extras["place_gap"]) >= 20 for r in negatives)
        assert all(r.image_a.is_file() and r.image_b.is_file() for r in records)
        places_by_split[name] = {r.image_a.name for r in records} | {r.image_b.name for r in records}
    assert not places_by_split["train"] & places_by_split["test"]
    assert not places_by_split["train"] & places_by_split["val"]
    assert not places_by_split["val"] & places_by_split["test"]
    assert summary.counts["train pairs"] == 600
    assert validate(tmp_path / "a", progress=False).ok


def test_camvid_segmentation(tmp_path: Path) -> None:
    source = shared("camvid_segnet_val")
    camvid_to_segmentation(source, tmp_path / "camvid", test_fraction=0.2, block=10)
    dataset = read_segmentation_dataset(tmp_path / "camvid" / "dataset.yaml")
    assert dataset.nc == 11 and dataset.names[3] == "Road" and dataset.ignore_index == 255
    train, test = dataset.images("train"), dataset.images("test")
    assert len(train) + len(test) == 101 and len(test) == 20
    assert not {p.name for p in train} & {p.name for p in test}
    image = test[0]
    original = cv2.imread(str(source / "labels" / image.name), cv2.IMREAD_UNCHANGED)
    mask = read_mask(dataset.mask_path_for(image))
    assert np.array_equal(mask == 255, original == 11) and np.array_equal(
        mask[original != 11], original[original != 11]
    )
    report = validate(tmp_path / "camvid", progress=False)
    assert report.ok and report.counts["masks"] == 101


def test_dota_boxes_are_oriented_extents(tmp_path: Path) -> None:
    source = shared("aerial_boxes_dota_sahi") / "dota"
    dota_to_detection(source, tmp_path / "yolo", to="yolo")
    dota_to_detection(source, tmp_path / "coco", to="coco")
    assert validate(tmp_path / "yolo", progress=False).ok and validate(tmp_path / "coco", progress=False).ok
    coco = COCO(str(tmp_path / "coco" / "train.json"))
    for stem in (
        "P1888",
        "P0004__1__0___0",
    ):  # the mmrotate tile is smaller than its labels: boxes get clipped
        image = next(i for i in coco.loadImgs(coco.getImgIds()) if i["file_name"].endswith(f"{stem}.png"))
        boxes = sorted(tuple(a["bbox"]) for a in coco.loadAnns(coco.getAnnIds(imgIds=[image["id"]])))
        expected = []
        for obj in read_dota_labels(source / "labelTxt" / f"{stem}.txt"):
            x0, y0 = np.clip(obj.points.min(axis=0), 0, [image["width"], image["height"]])
            x1, y1 = np.clip(obj.points.max(axis=0), 0, [image["width"], image["height"]])
            if x1 > x0 and y1 > y0:
                expected.append((x0, y0, x1 - x0, y1 - y0))
        assert len(boxes) == len(expected) > 0
        np.testing.assert_allclose(boxes, sorted(expected), atol=1e-3)
    assert coco.loadCats(coco.getCatIds(catNms=["plane"]))[0]["id"] == 1


def test_sahi_coco_to_yolo(tmp_path: Path) -> None:
    source = shared("aerial_boxes_dota_sahi") / "sahi_terrain"
    coco_to_yolo([source / "terrain2_coco.json"], tmp_path / "sahi")
    assert validate(tmp_path / "sahi", progress=False).ok
    data = json.loads((source / "terrain2_coco.json").read_text())
    labels = np.loadtxt(tmp_path / "sahi" / "labels" / "train" / "terrain2.txt", ndmin=2)
    x, y, w, h = data["annotations"][0]["bbox"]
    np.testing.assert_allclose(
        labels[0], [0, (x + w / 2) / 1024, (y + h / 2) / 682, w / 1024, h / 682], atol=1e-6
    )
    with (tmp_path / "sahi" / "dataset.yaml").open() as handle:
        assert "car" in handle.read()


def test_nordland_cli_writes_single_csv_without_split(tmp_path: Path) -> None:
    source = shared("nordland_tiny_64x32")
    code = vloc_data(
        [
            "convert",
            "nordland",
            str(source),
            "--out",
            str(tmp_path / "n"),
            "--max-places",
            "200",
            "--min-gap",
            "10",
            "--no-validate",
        ]
    )
    assert code == 0
    with (tmp_path / "n" / "pairs.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 400 and sum(int(r["label"]) for r in rows) == 200


def test_voc_devkit_layout_to_yolo(tmp_path: Path) -> None:
    from formats_builders import noise_image

    from vloc_train.data.formats.voc import VocAnnotation, VocObject, write_voc_xml

    root = tmp_path / "VOC"
    (root / "JPEGImages").mkdir(parents=True)
    (root / "ImageSets" / "Main").mkdir(parents=True)
    for index, name in enumerate(["dog", "cat", "dog"]):
        cv2.imwrite(str(root / "JPEGImages" / f"{index:06d}.jpg"), noise_image(index))
        # Devkit style: integer 1-based inclusive bounds, no <path>.
        annotation = VocAnnotation(f"{index:06d}.jpg", 64, 48, 3, [VocObject(name, 9.0, 4.0, 29.0, 24.0)])
        write_voc_xml(root / "Annotations" / f"{index:06d}.xml", annotation)
    (root / "ImageSets" / "Main" / "train.txt").write_text("000000\n000001\n")
    (root / "ImageSets" / "Main" / "val.txt").write_text("000002\n")
    assert "<xmin>10</xmin>" in (root / "Annotations" / "000000.xml").read_text()
    assert validate(root, progress=False).ok
    summary = voc_to_yolo(root, tmp_path / "yolo")
    assert summary.counts == {"images": 3, "objects": 3}
    labels = read_labels_for_comparison(tmp_path / "yolo" / "dataset.yaml")
    assert sorted(labels) == ["train/000000.jpg", "train/000001.jpg", "val/000002.jpg"]
    # Sorted class names: cat = 0, dog = 1; pixels 9..28 (0-based) -> centre 19, width 20.
    np.testing.assert_allclose(
        labels["train/000000.jpg"], [[1, 19 / 64, 14 / 48, 20 / 64, 20 / 48]], atol=1e-6
    )
