"""Segmentation metrics against torchmetrics' JaccardIndex, and the vloc-metrics segmentation CLI."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torchmetrics.classification import MulticlassAccuracy, MulticlassJaccardIndex
from vloc_runtime.segmentation import colour_mask

from vloc_train.cli.metrics import main as metrics_main
from vloc_train.metrics.segmentation import SegmentationScores, confusion_matrix, save_overlay_png


def _random_masks(seed: int, num_classes: int, ignore_index: int, shape=(4, 37, 53)):
    rng = np.random.default_rng(seed)
    target = rng.integers(0, num_classes, size=shape)
    # predictions right 70% of the time so IoUs are neither 0 nor 1
    prediction = np.where(rng.random(shape) < 0.7, target, rng.integers(0, num_classes, size=shape))
    target[rng.random(shape) < 0.1] = ignore_index
    return prediction, target


@pytest.mark.parametrize("seed, num_classes, ignore_index", [(0, 5, 255), (1, 12, 11), (2, 3, 255)])
def test_miou_and_per_class_iou_match_torchmetrics(seed: int, num_classes: int, ignore_index: int) -> None:
    prediction, target = _random_masks(seed, num_classes, ignore_index)
    if num_classes == 5:
        target[target == 3] = 1  # class 3 never in gt ...
        prediction[prediction == 3] = 1  # ... nor predicted: absent, must be left out of the mean
    ours = SegmentationScores(num_classes, ignore_index)
    for p, t in zip(prediction, target):  # batch-wise accumulation equals one big update
        ours.update(p, t)
    scores = ours.compute()
    tm_macro = MulticlassJaccardIndex(num_classes=num_classes, ignore_index=ignore_index, average="macro")
    tm_none = MulticlassJaccardIndex(num_classes=num_classes, ignore_index=ignore_index, average="none")
    tm_acc = MulticlassAccuracy(num_classes=num_classes, ignore_index=ignore_index, average="micro")
    p_t, t_t = torch.from_numpy(prediction), torch.from_numpy(target)
    assert abs(scores["miou"] - float(tm_macro(p_t, t_t))) < 1e-6
    assert abs(scores["pixel_acc"] - float(tm_acc(p_t, t_t))) < 1e-6
    per_class_tm = tm_none(p_t, t_t).double().numpy()
    for class_id in range(num_classes):
        if class_id == ignore_index:
            assert str(class_id) not in scores["iou_per_class"]
        elif scores["iou_per_class"][str(class_id)] is None:
            assert class_id == 3 and num_classes == 5
        else:
            assert abs(scores["iou_per_class"][str(class_id)] - per_class_tm[class_id]) < 1e-6


def test_hand_computed_example() -> None:
    prediction = np.array([0, 0, 1, 1, 2])
    target = np.array([0, 1, 1, 1, 255])
    confusion = confusion_matrix(prediction, target, 3, 255)
    assert confusion.tolist() == [[1, 0, 0], [1, 2, 0], [0, 0, 0]]
    acc = SegmentationScores(3, 255)
    acc.update(prediction, target)
    scores = acc.compute()
    assert scores["iou_per_class"] == {"0": 0.5, "1": pytest.approx(2 / 3), "2": None}
    assert scores["miou"] == pytest.approx((0.5 + 2 / 3) / 2)
    assert scores["pixel_acc"] == pytest.approx(3 / 4)


def test_out_of_range_values_are_rejected() -> None:
    with pytest.raises(ValueError, match="ground truth holds class id 7, outside 0..2"):
        confusion_matrix(np.zeros(3), np.array([0, 7, 255]), 3, 255)
    with pytest.raises(ValueError, match="prediction holds class id 3"):
        confusion_matrix(np.array([0, 3]), np.array([0, 1]), 3, 255)


def test_colourise_and_overlay_png(tmp_path: Path) -> None:
    mask = np.array([[0, 1], [2, 255]], dtype=np.uint8)
    palette = [(255, 0, 0), (0, 255, 0), (0, 0, 255)]
    assert colour_mask(mask, palette).tolist() == [[[0, 0, 255], [0, 255, 0]], [[255, 0, 0], [0, 0, 0]]]  # BGR
    wide = np.array([[300, 2]], dtype=np.uint16)  # uint16 masks keep ids above 255
    assert colour_mask(wide, [(1, 2, 3)] * 301, ignore_index=None).tolist() == [[[3, 2, 1], [3, 2, 1]]]
    image = np.full((2, 2, 3), 100, np.uint8)
    path = save_overlay_png(tmp_path / "o.png", image, mask, palette, target=mask)
    written = cv2.imread(str(path))
    assert written.shape == (2, 6, 3)
    assert written[0, 2].tolist() == [50, 50, 178]  # 0.5 * 100 + 0.5 * 255 = 177.5, rounded; BGR


def _write_masks(folder: Path, masks: dict[str, np.ndarray]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, mask in masks.items():
        cv2.imwrite(str(folder / name), mask.astype(np.uint8))


def test_cli_scores_folders_like_torchmetrics(tmp_path: Path, capsys) -> None:
    prediction, target = _random_masks(3, 4, 255, shape=(3, 20, 30))
    _write_masks(tmp_path / "gt", {f"{i:03d}.png": t for i, t in enumerate(target)})
    _write_masks(tmp_path / "pred", {f"{i:03d}.png": p for i, p in enumerate(prediction)})
    (tmp_path / "data.yaml").write_text("names: [road, grass, roof, water]\nignore_index: 255\n")
    code = metrics_main(["segmentation", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"),
                         "--classes", str(tmp_path / "data.yaml")])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    reference = MulticlassJaccardIndex(num_classes=4, ignore_index=255)(torch.from_numpy(prediction), torch.from_numpy(target))
    assert abs(result["miou"] - float(reference)) < 1e-6
    assert set(result["iou_per_class"]) == {"road", "grass", "roof", "water"}
    assert result["num_images"] == 3


def test_cli_reports_size_mismatch_and_bad_values(tmp_path: Path, capsys) -> None:
    _write_masks(tmp_path / "gt", {"a.png": np.zeros((4, 4))})
    _write_masks(tmp_path / "pred", {"a.png": np.zeros((4, 5))})
    (tmp_path / "classes.txt").write_text("0 Sky\n1 Road\n")
    args = ["segmentation", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"), "--classes", str(tmp_path / "classes.txt")]
    assert metrics_main(args) == 2
    assert "mask is 5x4 but ground truth a.png is 4x4" in capsys.readouterr().err
    _write_masks(tmp_path / "pred", {"a.png": np.full((4, 4), 9)})
    assert metrics_main(args) == 2
    assert "prediction holds class id 9" in capsys.readouterr().err


def _camvid() -> Path | None:
    root = Path(os.environ.get("VLOC_SHARED_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
    folder = root / "camvid_segnet_val"
    return folder if folder.is_dir() else None


@pytest.mark.skipif(_camvid() is None, reason="shared CamVid sample not found (set VLOC_SHARED_DATA)")
def test_cli_on_real_camvid_labels_scores_perfect_self_agreement(capsys) -> None:
    folder = _camvid()
    code = metrics_main(["segmentation", "--gt", str(folder / "labels"), "--pred", str(folder / "labels"),
                         "--classes", str(folder / "classes.txt"), "--ignore-index", "11"])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert result["miou"] == 1.0 and result["pixel_acc"] == 1.0
    assert "Unlabelled (void; usually ignored)" not in result["iou_per_class"]
    assert len(result["iou_per_class"]) == 11
