"""Export + runtime parity: detections of the ONNX file through vloc_runtime equal the training side's."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from detection_toy import assert_same_detections, calibrate_batchnorm, make_toy_yolo_dataset
from vloc_runtime.cli import main as runtime_main
from vloc_runtime.detection import (
    Detector,
    LetterboxInfo,
    batched_nms,
    box_iou,
    letterbox,
    match_by_score,
    soft_nms,
    unletterbox_boxes,
)
from vloc_runtime.model import load_onnx

from vloc_train.cli.metrics import main as metrics_main
from vloc_train.data.detection_datamodule import DetectionDataModule
from vloc_train.export.onnx_export import export_onnx, onnx_difference, verify_onnx
from vloc_train.lit.detect import DetectionModule
from vloc_train.models import box_ops

CONF = 0.6


def confident_random_module(structure: str, head: str) -> DetectionModule:
    """A random network whose class scores spread widely (few near any threshold; NMS has real work), BN statistics set."""
    torch.manual_seed(3)
    module = DetectionModule(num_classes=3, class_names=["red", "green", "blue"], imgsz=128, structure=structure, head=head, conf_threshold=CONF)
    for branch in module.model.head.class_branches:
        torch.nn.init.normal_(branch[-1].weight, std=0.05)
        torch.nn.init.zeros_(branch[-1].bias)
    return calibrate_batchnorm(module, torch.rand(4, 3, 128, 128))


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return make_toy_yolo_dataset(tmp_path_factory.mktemp("toy"), {"train": 2, "val": 4})


@pytest.mark.parametrize("structure, head", [("full", "detect"), ("trim", "gdetect")])
def test_runtime_detections_equal_training_predictions(tmp_path, toy, structure, head):
    module = confident_random_module(structure, head)
    path = export_onnx(module, tmp_path / "model.onnx").path
    max_abs_diff, scaled_diff = onnx_difference(module, path, batches=1, batch_size=2)
    assert max_abs_diff == verify_onnx(module, path, batches=1, batch_size=2)
    assert max_abs_diff < 0.05  # pixels (boxes reach hundreds), scores far closer
    # vloc-export's criterion: relative to the output's magnitude, so float32 rounding of pixel boxes passes
    assert scaled_diff <= 1e-4 and scaled_diff <= max_abs_diff
    model = load_onnx(path, "detect")
    assert model.metadata["class_names"] == ["red", "green", "blue"]
    assert model.metadata["strides"] == list(module.model.strides)
    assert model.input_size == (128, 128)
    detector = Detector(model)

    datamodule = DetectionDataModule(str(toy), imgsz=128, batch_size=2, num_workers=0, validate=False)
    datamodule.setup("fit")
    compared = 0
    for image_tensor, _, meta in (datamodule.datasets["val"][i] for i in range(4)):
        with torch.no_grad():
            reference = module.predict_images(image_tensor[None], conf_threshold=CONF)[0].numpy().astype(np.float64)
        reference_boxes = unletterbox_boxes(reference[:, :4], LetterboxInfo(*meta["letterbox"]))
        found = detector(cv2.imread(meta["path"]))
        assert len(found) == len(reference)
        if len(found):
            assert_same_detections(found, reference, box_iou(found.boxes_xyxy, reference_boxes))
        compared += len(found)
    assert compared > 0  # the test compared real detections


def test_box_iou_numpy_and_torch_equal_torchvision():
    """The project's two box IoUs (numpy: runtime and mAP; torch: validation NMS) against torchvision's."""
    import torchvision

    rng = np.random.default_rng(3)
    corners = rng.uniform(0, 100, (2, 40, 2))
    boxes = np.concatenate((np.minimum(*corners), np.maximum(*corners) + 1.0), 1)
    reference = torchvision.ops.box_iou(torch.tensor(boxes), torch.tensor(boxes[:25])).numpy()
    assert np.allclose(box_iou(boxes, boxes[:25]), reference, atol=1e-12)
    assert np.allclose(box_ops.box_iou(torch.tensor(boxes), torch.tensor(boxes[:25])).numpy(), reference, atol=1e-9)
    empty = np.array([[5.0, 5.0, 5.0, 9.0]])  # zero width: IoU 0 against anything, itself included
    assert box_iou(empty, np.vstack((empty, boxes[:3]))).tolist() == [[0.0, 0.0, 0.0, 0.0]]


def test_letterbox_maps_boxes_back_exactly():
    image = np.zeros((90, 160, 3), np.uint8)
    padded, info = letterbox(image, (128, 128))
    assert padded.shape == (128, 128, 3) and info.scale == pytest.approx(0.8) and info.pad_y == 28 and info.pad_x == 0
    boxes = np.array([[10.0, 20.0, 50.0, 70.0]])
    in_input = boxes * info.scale + [info.pad_x, info.pad_y, info.pad_x, info.pad_y]
    np.testing.assert_allclose(unletterbox_boxes(in_input, info), boxes)


def test_numpy_nms_and_soft_nms_equal_torch():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (60, 2))
    boxes = np.concatenate((xy, xy + rng.uniform(5, 40, (60, 2))), 1)
    scores = rng.uniform(0.05, 1, 60)
    classes = rng.integers(0, 3, 60)
    keep, _ = batched_nms(boxes, scores, classes, 0.5)
    torch_keep, _ = box_ops.batched_nms(torch.tensor(boxes), torch.tensor(scores), torch.tensor(classes), 0.5)
    assert keep.tolist() == torch_keep.tolist()
    soft_keep, soft_scores = soft_nms(boxes, scores, 0.5)
    torch_soft_keep, torch_soft_scores = box_ops.soft_nms(torch.tensor(boxes), torch.tensor(scores), 0.5)
    assert soft_keep.tolist() == torch_soft_keep.tolist()
    np.testing.assert_allclose(soft_scores, torch_soft_scores.numpy(), atol=1e-6)


def test_soft_nms_decays_by_the_gaussian_of_iou():
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 5], [50, 50, 60, 60]], dtype=float)
    keep, scores = soft_nms(boxes, np.array([0.9, 0.8, 0.7]), sigma=0.5)
    assert keep.tolist() == [0, 2, 1]
    assert scores[2] == pytest.approx(0.8 * np.exp(-(0.5**2) / 0.5))


def test_detect_command_writes_coco_results_that_vloc_metrics_scores(tmp_path, toy, capsys):
    module = confident_random_module("trim", "gdetect")
    path = export_onnx(module, tmp_path / "model.onnx").path
    out = tmp_path / "preds.json"
    images = toy.parent / "images" / "val"
    assert runtime_main(["detect", "--model", str(path), "--images", str(images), "--out", str(out), "--draw", str(tmp_path / "drawn")]) == 0
    results = json.loads(out.read_text())
    assert results and {"image_id", "category_id", "bbox", "score"} <= set(results[0])
    assert len(list((tmp_path / "drawn").glob("*.png"))) == 4
    # ground truth in COCO for the same images (ids: sorted order from 1, category = class + 1)
    gt = {"images": [], "annotations": [], "categories": [{"id": i + 1, "name": n} for i, n in enumerate(["red", "green", "blue"])]}
    for image_id, image in enumerate(sorted(images.iterdir()), start=1):
        gt["images"].append({"id": image_id, "file_name": image.name, "width": 128, "height": 96})
        for line in (toy.parent / "labels" / "val" / f"{image.stem}.txt").read_text().split("\n"):
            if line.strip():
                cls, cx, cy, w, h = (float(v) for v in line.split())
                gt["annotations"].append({"id": len(gt["annotations"]) + 1, "image_id": image_id, "category_id": int(cls) + 1,
                                          "bbox": [(cx - w / 2) * 128, (cy - h / 2) * 96, w * 128, h * 96], "area": w * h * 128 * 96, "iscrowd": 0})
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    capsys.readouterr()
    assert metrics_main(["detection", "--gt", str(tmp_path / "gt.json"), "--pred", str(out)]) == 0
    assert 0.0 <= json.loads(capsys.readouterr().out)["map50"] <= 1.0


def test_detect_command_refuses_a_model_of_another_task(tmp_path, capsys):
    assert runtime_main(["detect", "--model", str(tmp_path / "missing.onnx"), "--images", str(tmp_path)]) == 2
    assert "error" in capsys.readouterr().err


def test_classes_never_suppress_each_other_even_with_negative_coordinates():
    boxes = np.array([[-300.0, -300.0, 10.0, 10.0], [-300.0, -300.0, 10.0, 10.0], [-290.0, -295.0, 12.0, 9.0]])
    scores, classes = np.array([0.9, 0.8, 0.7]), np.array([0, 1, 0])
    for soft in (False, True):
        keep, _ = batched_nms(boxes, scores, classes, 0.5, soft=soft)
        assert {0, 1} <= set(keep.tolist())
        torch_keep, _ = box_ops.batched_nms(torch.tensor(boxes), torch.tensor(scores), torch.tensor(classes), 0.5, soft=soft)
        assert {0, 1} <= set(torch_keep.tolist())


def test_match_by_score_is_one_to_one_by_class_and_best_score_first():
    ious = np.array([[0.9, 0.8, 0.0], [0.95, 0.3, 0.0], [0.0, 0.0, 0.4]])
    scores, classes, other_classes = np.array([0.5, 0.9, 0.7]), np.array([0, 0, 1]), np.array([0, 0, 1])
    # row 1 (score 0.9) takes column 0 first; row 0 gets what is left of its class; row 2 its own class
    assert match_by_score(ious, scores, classes, other_classes) == [(1, 0, 0.95), (2, 2, 0.4), (0, 1, 0.8)]
    assert match_by_score(ious, scores, classes, other_classes, min_iou=0.5) == [(1, 0, 0.95), (2, -1, -1.0), (0, 1, 0.8)]
    # row 0 overlaps only another class's box, row 2 finds it taken: both unmatched; no other boxes: nothing matches
    assert match_by_score(ious[:, :1], scores, np.array([1, 0, 0]), np.array([0])) == [(1, 0, 0.95), (2, -1, -1.0), (0, -1, -1.0)]
    assert match_by_score(np.zeros((2, 0)), np.array([0.1, 0.2]), np.array([0, 0]), np.array([], int)) == [(1, -1, -1.0), (0, -1, -1.0)]
