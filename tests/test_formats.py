"""Pairs CSV and YOLO readers: good input parses, every bad row is named by file and line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from vloc_runtime.formats import FormatError

from vloc_train.data.formats.pairs import parse_pairs_csv, read_pairs_csv, write_pairs_csv
from vloc_train.data.formats.yolo import (
    label_path_for,
    parse_yolo_labels,
    read_yolo_dataset,
    read_yolo_labels,
    write_yolo_dataset_yaml,
    write_yolo_labels,
)


def test_pairs_csv_resolves_paths_and_keeps_extras(tmp_path: Path) -> None:
    write_pairs_csv(
        tmp_path / "sub" / "train.csv",
        [{"image_a": "images/a.png", "image_b": "../b.png", "label": 1, "distance_m": 0.5}],
        extra_columns=["distance_m"],
    )
    (record,) = read_pairs_csv(tmp_path / "sub" / "train.csv")
    assert record.image_a == (tmp_path / "sub" / "images" / "a.png").resolve()
    assert record.image_b == (tmp_path / "b.png").resolve()
    assert record.label == 1 and record.extras == {"distance_m": "0.5"} and record.line == 2


def test_pairs_csv_reports_every_bad_row_with_line(tmp_path: Path) -> None:
    path = tmp_path / "pairs.csv"
    path.write_text("image_a,image_b,label\na.png,b.png,1\na.png,b.png,yes\n,b.png,0\na.png,b.png,0,extra\n")
    records, problems = parse_pairs_csv(path)
    assert len(records) == 1
    assert [p.line for p in problems] == [3, 4, 5]
    assert "label" in str(problems[0]) and "image_a" in str(problems[1])
    with pytest.raises(FormatError, match=r"pairs.csv:3: field label"):
        read_pairs_csv(path)


def test_pairs_csv_missing_column(tmp_path: Path) -> None:
    path = tmp_path / "pairs.csv"
    path.write_text("left,right,label\na,b,1\n")
    with pytest.raises(FormatError, match=r"pairs.csv:1: missing column\(s\) image_a, image_b"):
        read_pairs_csv(path)


def _pose_dataset(root: Path) -> Path:
    (root / "images" / "train").mkdir(parents=True)
    (root / "images" / "train" / "b.png").write_bytes(b"")
    (root / "images" / "train" / "a.jpg").write_bytes(b"")
    yaml_path = root / "data.yaml"
    write_yolo_dataset_yaml(
        yaml_path, ["m0", "m1", "m2"], {"train": "images/train", "val": "images/val"}, kpt_shape=[5, 3]
    )
    return yaml_path


def test_yolo_dataset_yaml(tmp_path: Path) -> None:
    dataset = read_yolo_dataset(_pose_dataset(tmp_path))
    assert dataset.names == ["m0", "m1", "m2"] and dataset.nc == 3 and dataset.kpt_shape == (5, 3)
    assert dataset.row_width == 20
    assert [p.name for p in dataset.images("train")] == ["a.jpg", "b.png"]
    assert dataset.images("val") == []
    with pytest.raises(FormatError, match="no 'test' split"):
        dataset.images("test")


def test_yolo_names_dict_and_nc_mismatch(tmp_path: Path) -> None:
    path = tmp_path / "d.yaml"
    path.write_text("train: images\nnames:\n  0: car\n  1: person\n")
    assert read_yolo_dataset(path).names == ["car", "person"]
    path.write_text("train: images\nnc: 3\nnames: [car, person]\n")
    with pytest.raises(FormatError, match=r"d.yaml:2: field nc: 3 but names lists 2"):
        read_yolo_dataset(path)
    path.write_text("train: images\nnames:\n  0: car\n  2: person\n")
    with pytest.raises(FormatError, match="without gaps"):
        read_yolo_dataset(path)


def test_label_path_for_replaces_last_images_folder() -> None:
    assert label_path_for("/d/images/x/images/train/a.png") == Path("/d/images/x/labels/train/a.txt")
    assert label_path_for("/d/pics/a.png") == Path("/d/pics/a.txt")


def test_yolo_labels_round_trip_with_keypoints(tmp_path: Path) -> None:
    labels = np.array(
        [[1, 0.5, 0.25, 0.2, 0.1, 0.41, 0.21, 2, 0.59, 0.21, 2, 0.59, 0.29, 1, 0.41, 0.29, 2, 0.5, 0.25, 2]],
        dtype=np.float32,
    )
    write_yolo_labels(tmp_path / "a.txt", labels)
    back = read_yolo_labels(tmp_path / "a.txt", 3, (5, 3))
    np.testing.assert_allclose(back, labels, atol=1e-6)


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("3 0.5 0.5 0.1 0.1", "class id 3 out of range"),
        ("1.5 0.5 0.5 0.1 0.1", "class id 1.5 out of range"),
        ("0 1.5 0.5 0.1 0.1", "cx outside [0, 1]"),
        ("0 0.5 0.5 0 0.1", "non-positive box size"),
        ("0 0.5 0.5 -0.1 0.1", "non-positive box size"),
        ("0 0.98 0.5 0.1 0.1", "box edges"),
        ("0 0.5 0.5 0.1", "expected 5 numbers"),
        ("0 0.5 zero 0.1 0.1", "non-numeric"),
    ],
)
def test_yolo_label_errors_name_file_and_line(tmp_path: Path, line: str, message: str) -> None:
    path = tmp_path / "labels.txt"
    path.write_text(f"0 0.5 0.5 0.2 0.2\n{line}\n")
    rows, problems = parse_yolo_labels(path, 3)
    assert len(rows) == 1 and len(problems) >= 1
    assert problems[0].line == 2 and message in str(problems[0]) and str(path) in str(problems[0])


def test_yolo_keypoint_errors(tmp_path: Path) -> None:
    path = tmp_path / "labels.txt"
    path.write_text(
        "0 0.5 0.5 0.2 0.2 0.4 0.4 2 0.6 0.4 2\n0 0.5 0.5 0.2 0.2 0.4 0.4 2\n0 0.5 0.5 0.2 0.2 1.4 0.4 2 0.6 0.4 3\n0 0.5 0.5 0.2 0.2 1.4 0.4 0 0.6 0.4 2\n"
    )
    rows, problems = parse_yolo_labels(path, 1, (2, 3))
    assert len(rows) == 2  # line 4: an unlabelled keypoint (v = 0) may lie anywhere
    messages = [(p.line, str(p)) for p in problems]
    assert messages[0][0] == 2 and "expected 11 numbers" in messages[0][1]
    assert any(line == 3 and "keypoint 0" in text and "outside" in text for line, text in messages)
    assert any(line == 3 and "visibility 3" in text for line, text in messages)
