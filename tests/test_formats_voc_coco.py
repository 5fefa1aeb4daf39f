"""VOC, COCO, mask and image-integrity readers: conventions and errors with file and line."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from vloc_runtime.formats import FormatError
from vloc_runtime.segmentation import colour_mask

from vloc_train.data.formats.coco import parse_coco_json
from vloc_train.data.formats.images import decode_image
from vloc_train.data.formats.masks import read_mask, read_segmentation_dataset, write_mask
from vloc_train.data.formats.voc import VocAnnotation, VocObject, parse_voc_xml, read_voc_xml, write_voc_xml

VOC_TEXT = """<annotation>
  <filename>a.png</filename>
  <size><width>64</width><height>48</height><depth>3</depth></size>
  <object>
    <name>car</name>
    <bndbox><xmin>1</xmin><ymin>11</ymin><xmax>10</xmax><ymax>20</ymax></bndbox>
  </object>
  <object>
    <name>car</name>
    <bndbox><xmin>30</xmin><ymin>5</ymin><xmax>20</xmax><ymax>9</ymax></bndbox>
  </object>
  <object>
    <bndbox><xmin>1</xmin><ymin>1</ymin><xmax>2</xmax><ymax>2</ymax></bndbox>
  </object>
</annotation>
"""


def test_voc_reads_devkit_one_based_inclusive_boxes(tmp_path: Path) -> None:
    path = tmp_path / "a.xml"
    path.write_text(VOC_TEXT)
    annotation, problems = parse_voc_xml(path)
    # Pixels 0..9 (0-based) inclusive = continuous edges [0, 10].
    first = annotation.objects[0]
    assert (first.xmin, first.ymin, first.xmax, first.ymax) == (0.0, 10.0, 10.0, 20.0)
    assert [(p.line, "non-positive box size" in str(p)) for p in problems][0] == (10, True)
    assert problems[1].line == 12 and "without <name>" in str(problems[1])
    with pytest.raises(FormatError, match=r"a.xml:10:"):
        read_voc_xml(path)


def test_voc_write_read_is_lossless(tmp_path: Path) -> None:
    annotation = VocAnnotation(
        "b.png", 64, 48, 3, [VocObject("m1", 3.25, 4.5, 20.125, 30.0, keypoints=[3.25, 4.5, 2, 20.1, 30, 1])]
    )
    write_voc_xml(tmp_path / "b.xml", annotation)
    assert "<xmin>4.25</xmin>" in (tmp_path / "b.xml").read_text()  # 1-based in the file
    back = read_voc_xml(tmp_path / "b.xml").objects[0]
    assert (back.xmin, back.ymin, back.xmax, back.ymax) == (3.25, 4.5, 20.125, 30.0)
    assert back.keypoints == [3.25, 4.5, 2, 20.1, 30, 1]


def test_voc_malformed_xml_names_line(tmp_path: Path) -> None:
    path = tmp_path / "c.xml"
    path.write_text("<annotation>\n<filename>x</filename>\n<size>\n</annotation>\n")
    _, problems = parse_voc_xml(path)
    assert problems[0].line == 4 and "not well-formed" in str(problems[0])


def test_coco_problems_name_the_element(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    path.write_text(
        '{"images": [{"id": 1, "file_name": "a.png", "width": 10, "height": 10}, {"id": 1, "file_name": "b.png", "width": 0, "height": 5}],'
        ' "categories": [{"id": 3, "name": "car"}],'
        ' "annotations": [{"id": 1, "image_id": 1, "category_id": 3, "bbox": [0, 0, 5, 5]},'
        ' {"id": 1, "image_id": 2, "category_id": 4, "bbox": [8, 8, 5, 5]}, {"id": 3, "image_id": 1, "category_id": 3, "bbox": [1, 1, 0, 2]}]}'
    )
    _, problems = parse_coco_json(path)
    text = "\n".join(str(p) for p in problems)
    assert (
        "images[1]: duplicate image id 1" in text
        and "images[1] (b.png): width must be a positive number" in text
    )
    assert (
        "annotations[1]: duplicate annotation id 1" in text
        and "annotations[1]: image_id 2 is not in images" in text
    )
    assert "annotations[1]: category_id 4 is not in categories" in text
    assert "annotations[2]: non-positive box size 0x2" in text
    path.write_text('{"images": [\n  {"id": 1,}\n]}')
    _, problems = parse_coco_json(path)
    assert problems[0].line == 2 and "not valid JSON" in str(problems[0])


def test_masks_round_trip_and_reject_colour(tmp_path: Path) -> None:
    mask = np.random.default_rng(0).integers(0, 4, (20, 30)).astype(np.uint8)
    write_mask(tmp_path / "m.png", mask)
    assert np.array_equal(read_mask(tmp_path / "m.png"), mask)
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(FormatError, match="single-channel"):
        read_mask(tmp_path / "rgb.png")
    colours = colour_mask(mask, [[255, 0, 0], [0, 255, 0], [0, 0, 255]], ignore_index=3)
    assert tuple(colours[mask == 0][0]) == (0, 0, 255)  # BGR of red
    assert not colours[mask == 3].any()


def test_segmentation_yaml_checks(tmp_path: Path) -> None:
    path = tmp_path / "d.yaml"
    path.write_text("train: images/train\nnames: [road, grass]\nignore_index: 1\n")
    with pytest.raises(FormatError, match=r"d.yaml:3: field ignore_index: 1 is also the id of class 'grass'"):
        read_segmentation_dataset(path)
    path.write_text("train: images/train\nnames: [road, grass]\nignore_index: 255\npalette: [[1, 2, 3]]\n")
    with pytest.raises(FormatError, match=r"d.yaml:4: field palette"):
        read_segmentation_dataset(path)
    path.write_text("train: images/train\nnames: {0: road, 1: grass}\nignore_index: 255\ndepth_scale: 1000\n")
    dataset = read_segmentation_dataset(path)
    assert dataset.names == ["road", "grass"] and dataset.depth_scale == 1000.0 and len(dataset.palette) == 2
    assert (
        dataset.mask_path_for(tmp_path / "images" / "train" / "a.jpg")
        == tmp_path / "masks" / "train" / "a.png"
    )


def test_decode_image_catches_truncation_and_garbage(tmp_path: Path) -> None:
    image = np.random.default_rng(1).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    for suffix in (".png", ".jpg"):
        ok, buffer = cv2.imencode(suffix, image)
        data = buffer.tobytes()
        (tmp_path / f"good{suffix}").write_bytes(data)
        (tmp_path / f"cut{suffix}").write_bytes(data[: len(data) - 40])
        assert decode_image(tmp_path / f"good{suffix}")[1] is None
        assert "truncated" in decode_image(tmp_path / f"cut{suffix}")[1]
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "text.png").write_bytes(b"not an image at all")
    assert decode_image(tmp_path / "empty.png")[1] == "empty file"
    assert "cannot decode" in decode_image(tmp_path / "text.png")[1]
    assert decode_image(tmp_path / "missing.png")[1] == "image not found"
