"""``vloc-data validate``: a clean set passes; each kind of damage is reported with file (and line)."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from formats_builders import (
    make_coco_set,
    make_pairs_set,
    make_segmentation_set,
    make_voc_set,
    make_yolo_pose_set,
    noise_image,
)

from vloc_train.cli.data import main as vloc_data
from vloc_train.data.validate import DatasetValidationError, require_valid, validate


def _messages(report) -> list[str]:
    return [str(problem) for problem in report.problems]


def truncate(path: Path, keep: float = 0.6) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def test_clean_sets_pass(tmp_path: Path) -> None:
    builders = [make_yolo_pose_set, make_pairs_set, make_segmentation_set, make_coco_set, make_voc_set]
    for builder in builders:
        root = tmp_path / builder.__name__
        target = builder(root)
        for path in (target, root):
            report = validate(path, progress=False)
            assert report.ok, report.format_report()
            assert report.counts.get("images", 0) + report.counts.get("annotations", 0) > 0


def test_detects_kind_from_folder(tmp_path: Path) -> None:
    make_yolo_pose_set(tmp_path / "y")
    make_pairs_set(tmp_path / "p")
    (tmp_path / "p" / "dataset.yaml").write_text(
        "preset: pairs\nseed: 0\n"
    )  # generation parameters, not a dataset YAML
    make_segmentation_set(tmp_path / "s")
    assert validate(tmp_path / "y", progress=False).kinds == ["yolo"]
    assert validate(tmp_path / "p", progress=False).kinds == ["pairs"]
    assert validate(tmp_path / "s", progress=False).kinds == ["segmentation"]


def test_pairs_dataset_yaml_lists_its_csvs(tmp_path: Path) -> None:
    make_pairs_set(tmp_path)
    (tmp_path / "dataset.yaml").write_text("task: pairs\ntrain: train.csv\n")
    report = validate(tmp_path / "dataset.yaml", progress=False)
    assert report.ok and report.kinds == ["pairs"] and report.counts["pairs"] == 8


def test_truncated_and_corrupt_images_are_caught(tmp_path: Path) -> None:
    yaml_path = make_yolo_pose_set(tmp_path)
    png = tmp_path / "images" / "train" / "0000.png"
    truncate(png)
    jpeg = tmp_path / "images" / "train" / "0001.jpg"
    ok, buffer = cv2.imencode(".jpg", noise_image(7))
    jpeg.write_bytes(buffer.tobytes()[: int(len(buffer) * 0.7)])
    (tmp_path / "images" / "train" / "0001.png").unlink()  # its label now belongs to the cut JPEG
    garbage = tmp_path / "images" / "train" / "0002.png"
    garbage.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 100 + b"IEND\xaeB`\x82")
    report = validate(yaml_path, progress=False)
    text = "\n".join(_messages(report))
    assert not report.ok
    assert f"{png}: error: truncated PNG" in text
    assert f"{jpeg}: error: truncated JPEG" in text
    assert f"{garbage}: error: cannot decode image" in text


def test_label_errors_name_file_and_line(tmp_path: Path) -> None:
    yaml_path = make_yolo_pose_set(tmp_path)
    label = tmp_path / "labels" / "train" / "0001.txt"
    lines = label.read_text().splitlines()
    fields = lines[1].split()
    bad_class = " ".join(["7", *fields[1:]])
    wrong_keypoints = " ".join(fields[:-3])
    outside = " ".join([fields[0], "1.2", *fields[2:]])
    label.write_text("\n".join([lines[0], bad_class, wrong_keypoints, outside]) + "\n")
    (tmp_path / "labels" / "val" / "0002.txt").unlink()
    (tmp_path / "labels" / "val" / "9999.txt").write_text("")
    report = validate(yaml_path, progress=False)
    text = "\n".join(_messages(report))
    assert f"{label}:2: error: class id 7 out of range" in text
    assert f"{label}:3: error: expected 20 numbers" in text
    assert f"{label}:4: error: box cx outside [0, 1]" in text
    assert f"{tmp_path / 'labels' / 'val' / '0002.txt'}: error: missing label file" in text
    assert f"{tmp_path / 'labels' / 'val' / '9999.txt'}: error: label file without an image" in text
    assert len(report.problems) == 5


def test_keypoints_outside_their_box_warn(tmp_path: Path) -> None:
    yaml_path = make_yolo_pose_set(tmp_path)
    label = tmp_path / "labels" / "train" / "0000.txt"
    fields = label.read_text().split()
    fields[5] = "0.9"  # first corner's x far right of a box centred at 0.3
    label.write_text(" ".join(fields) + "\n")
    report = validate(yaml_path, progress=False)
    assert report.ok
    assert [str(w) for w in report.warnings] == [
        f"{label}: warning: 1 object(s) with labelled keypoints outside their box (first: class 0 at cx=0.3000 cy=0.4000)"
    ]


def test_duplicate_label_rows_warn_only(tmp_path: Path) -> None:
    yaml_path = make_yolo_pose_set(tmp_path)
    label = tmp_path / "labels" / "train" / "0000.txt"
    label.write_text(label.read_text() * 2)
    report = validate(yaml_path, progress=False)
    assert report.ok and any("duplicate label row" in str(w) for w in report.warnings)


def test_pairs_errors(tmp_path: Path) -> None:
    csv_path = make_pairs_set(tmp_path)
    lines = csv_path.read_text().splitlines()
    lines.append(lines[1])  # duplicate of line 2
    lines.append("images/000_winter.png,images/000_summer.png,1,0")  # the same pair reversed
    lines.append("images/nowhere.png,images/000_summer.png,0,10")
    lines.append("images/001_summer.png,images/002_winter.png,2,10")
    csv_path.write_text("\n".join(lines) + "\n")
    truncate(tmp_path / "images" / "003_winter.png")
    report = validate(csv_path, progress=False)
    text = "\n".join(_messages(report))
    assert f"{csv_path}:10: error: duplicate pair" in text and "first at line 2" in text
    assert f"{csv_path}:11: error: duplicate pair" in text
    assert f"{csv_path}:12: error: field image_a: image" in text and "nowhere.png does not exist" in text
    assert f"{csv_path}:13: error: field label: '2' is not 0 or 1" in text
    assert "003_winter.png: error: truncated PNG (no IEND chunk at the end) (referenced by train.csv:" in text
    assert len(report.problems) == 5


def test_pairs_leak_between_splits_is_a_warning(tmp_path: Path) -> None:
    csv_path = make_pairs_set(tmp_path)
    shutil.copy(csv_path, tmp_path / "test.csv")
    report = validate(tmp_path, progress=False)
    assert report.ok and any("leak between splits" in str(w) for w in report.warnings)


def test_segmentation_errors(tmp_path: Path) -> None:
    yaml_path = make_segmentation_set(tmp_path)
    masks = tmp_path / "masks" / "train"
    bad_values = np.full((48, 64), 1, np.uint8)
    bad_values[0, 0] = 7
    cv2.imwrite(str(masks / "000.png"), bad_values)
    cv2.imwrite(str(masks / "001.png"), np.zeros((40, 64), np.uint8))
    cv2.imwrite(str(masks / "002.png"), np.zeros((48, 64, 3), np.uint8))
    report = validate(yaml_path, progress=False)
    text = "\n".join(_messages(report))
    assert (
        f"{masks / '000.png'}: error: mask values [7] outside the class list (allowed 0..2 or ignore_index 255)"
        in text
    )
    assert f"{masks / '001.png'}: error: mask is 64x40 but image 001.png is 64x48" in text
    assert f"{masks / '002.png'}: error: mask has 3 channels" in text
    assert len(report.problems) == 3


def test_coco_and_voc_errors(tmp_path: Path) -> None:
    coco = make_coco_set(tmp_path / "coco")
    text = (
        coco.read_text()
        .replace('"category_id": 1', '"category_id": 9', 1)
        .replace('"width": 64', '"width": 65', 1)
    )
    coco.write_text(text)
    report = validate(coco, progress=False)
    messages = "\n".join(_messages(report))
    assert "annotations[0]: category_id 9 is not in categories" in messages
    assert "images[0]: declared 65x48 but 0.png is 64x48" in messages
    voc = make_voc_set(tmp_path / "voc")
    xml = voc / "train" / "1.xml"
    xml.write_text(
        xml.read_text()
        .replace("<name>car</name>", "<name>bus</name>")
        .replace("<xmax>30.5</xmax>", "<xmax>3</xmax>")
    )
    (voc / "train" / "0.xml").write_text("<annotation><filename>0.png</filename>\n<size>")
    report = validate(voc, progress=False)
    messages = "\n".join(_messages(report))
    assert f"{voc / 'train' / '0.xml'}:2: error: not well-formed XML" in messages
    assert f"{xml}:13: error: non-positive box size" in messages


def test_require_valid_raises_with_report(tmp_path: Path) -> None:
    csv_path = make_pairs_set(tmp_path)
    require_valid(csv_path, progress=False)
    truncate(tmp_path / "images" / "000_summer.png")
    with pytest.raises(DatasetValidationError, match="000_summer.png: truncated PNG"):
        require_valid(csv_path, progress=False)


def test_cli_exit_codes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    yaml_path = make_yolo_pose_set(tmp_path)
    assert vloc_data(["validate", str(yaml_path), "--quiet", "--json", str(tmp_path / "r.json")]) == 0
    assert '"ok": true' in (tmp_path / "r.json").read_text()
    (tmp_path / "labels" / "train" / "0000.txt").write_text("5 0.5 0.5 0.1 0.1\n")
    assert vloc_data(["validate", str(tmp_path), "--quiet"]) == 1
    assert "0000.txt:1: error: expected 20 numbers" in capsys.readouterr().out
    assert vloc_data(["validate", str(tmp_path / "missing")]) == 2


@pytest.mark.slow
def test_generated_pairs_set_validates_and_corruption_is_named(tmp_path: Path) -> None:
    from vloc_train.data.synth import generate

    root = generate("pairs", tmp_path / "pairs", seed=0, size="small")
    report = validate(root, progress=False)
    assert report.ok, report.format_report()
    victim = sorted((root / "images").glob("*.png"))[0]
    truncate(victim)
    report = validate(root, progress=False)
    assert not report.ok and any(p.file == str(victim) for p in report.problems)
    assert vloc_data(["validate", str(root), "--quiet"]) == 1


def test_cache_skips_unchanged_images_and_sees_changes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import vloc_train.data.validate as validate_module

    make_segmentation_set(tmp_path)
    calls: list[Path] = []
    real_decode = validate_module.decode_image

    def counting_decode(path, *args):
        calls.append(Path(path))
        return real_decode(path, *args)

    monkeypatch.setattr(validate_module, "decode_image", counting_decode)
    assert validate(tmp_path, progress=False).ok
    assert len(calls) == 6 and (tmp_path / ".vloc_validate_cache.json").is_file()  # 3 images + 3 masks
    calls.clear()
    assert validate(tmp_path, progress=False).ok and calls == []
    mask = tmp_path / "masks" / "train" / "001.png"
    cv2.imwrite(str(mask), np.full((48, 64), 9, np.uint8))
    report = validate(tmp_path, progress=False)
    assert calls == [mask] and "mask values [9] outside the class list" in str(report.problems[0])
    calls.clear()
    assert not validate(tmp_path, progress=False, cache=False).ok and len(calls) == 6


def test_camera_poses_and_markers_beside_a_dataset(tmp_path: Path) -> None:
    from vloc_runtime.formats import (
        CameraModel,
        Marker,
        Trajectory,
        write_camera_yaml,
        write_markers_csv,
        write_tum,
    )

    yaml_path = make_yolo_pose_set(tmp_path)
    write_camera_yaml(tmp_path / "camera.yaml", CameraModel.from_intrinsics(50, 50, 32, 24, 64, 48))
    write_markers_csv(tmp_path / "markers.csv", [Marker(0, 1.0, 2.0, 0.0, 0.5, 0.0)])
    identity = np.tile(np.eye(4), (3, 1, 1))
    write_tum(tmp_path / "poses" / "train.txt", Trajectory.from_matrices(range(3), identity))
    write_tum(tmp_path / "poses" / "val.txt", Trajectory.from_matrices(range(2), identity[:2]))
    report = validate(yaml_path, progress=False)
    assert [str(p) for p in report.problems] == [
        f"{tmp_path / 'poses' / 'val.txt'}: error: 2 poses for 3 images; expected one pose per image"
    ]
    assert report.counts["poses"] == 5
    cv2.imwrite(str(tmp_path / "images" / "val" / "0001.png"), noise_image(3, 40, 64))
    (tmp_path / "markers.csv").write_text("id,x,y,z,size_m,yaw_deg\n0,1,2,0,-1,0\n")
    text = "\n".join(_messages(validate(yaml_path, progress=False)))
    assert "camera.yaml: error: 1 image(s) differ from the camera's 64x48, e.g. 0001.png is 64x40" in text
    assert "markers.csv:2: error: field size_m: -1 must be positive" in text


def test_flight_sequences(tmp_path: Path) -> None:
    from vloc_runtime.formats import Trajectory, write_tum

    for name, frames, poses in (("loop/learning", 3, 3), ("loop/localization", 2, 3)):
        folder = tmp_path / name
        (folder / "images").mkdir(parents=True)
        for index in range(frames):
            cv2.imwrite(str(folder / "images" / f"{index:06d}.png"), noise_image(index))
        write_tum(
            folder / "poses.txt", Trajectory.from_matrices(range(poses), np.tile(np.eye(4), (poses, 1, 1)))
        )
    (tmp_path / "dataset.yaml").write_text("preset: flight\n")
    truncate(tmp_path / "loop" / "learning" / "images" / "000001.png")
    report = validate(tmp_path, progress=False)
    assert report.kinds == ["sequence"] and report.counts["images"] == 5
    text = "\n".join(_messages(report))
    assert "loop/localization/poses.txt: error: 3 poses for 2 images" in text
    assert "loop/learning/images/000001.png: error: truncated PNG" in text
    assert len(report.problems) == 2


def test_unsplit_yolo_set_is_split_all(tmp_path: Path) -> None:
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), noise_image(0))
    (tmp_path / "labels").mkdir()
    (tmp_path / "labels" / "a.txt").write_text("1 0.5 0.5 0.2 0.2\n")
    (tmp_path / "dataset.yaml").write_text(
        "names: [car, person]\nstatic_classes: [car]\ndynamic_classes: [person]\n"
    )
    report = validate(tmp_path, progress=False)
    assert report.ok and report.kinds == ["yolo"] and report.counts["labels"] == 1
