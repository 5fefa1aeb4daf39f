"""Rectangular ("rect") detector exports: export.imgsz = [height, width], runtime parity with H != W."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from detection_toy import (
    assert_same_detections,
    calibrate_batchnorm,
    make_toy_yolo_dataset,
)
from omegaconf import OmegaConf
from spine_run import inprocess
from test_runtime_detect import CONF, confident_random_module
from vloc_runtime.detection import Detector, box_iou, letterbox, match_by_score, unletterbox_boxes
from vloc_runtime.model import load_onnx
from vloc_runtime.subcommands import CommandError

from vloc_train.cli import export as export_cli
from vloc_train.export.onnx_export import export_onnx, max_stride, parse_image_size, verify_onnx


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    # 96 x 128 images: the 3:4 shape of a 480 x 640 camera frame, at a fifth of its size.
    return make_toy_yolo_dataset(tmp_path_factory.mktemp("toy"), {"val": 4})


def training_side_detections(module, image_bgr: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """What the training code predicts for the image letterboxed to ``size`` (h, w): (K, 6) in original pixels."""
    padded, info = letterbox(image_bgr, size)
    tensor = torch.from_numpy(np.ascontiguousarray(padded[:, :, ::-1].transpose(2, 0, 1))).float()[None] / 255.0
    with torch.no_grad():
        found = module.predict_images(tensor, conf_threshold=CONF)[0].numpy().astype(np.float64)
    found[:, :4] = unletterbox_boxes(found[:, :4], info)
    return found


@pytest.mark.parametrize(
    "structure, head, size",
    [("full", "detect", (96, 128)), ("trim", "gdetect", (96, 128)), ("trim", "gdetect", (128, 96))],
)
def test_rect_export_gives_the_training_side_detections(tmp_path, toy, structure, head, size):
    """(96, 128) fills a 96 x 128 image exactly (no padding); (128, 96) pads it top and bottom."""
    module = confident_random_module(structure, head)
    path = export_onnx(module, tmp_path / "rect.onnx", image_size=size).path
    model = load_onnx(path, "detect")
    assert model.input_size == size and model.session.get_inputs()[0].shape[2:] == list(size)
    assert verify_onnx(module, path, batches=1, batch_size=2) < 0.05
    detector = Detector(model)
    compared = 0
    for image_path in sorted((toy.parent / "images" / "val").glob("*.png")):
        image = cv2.imread(str(image_path))
        reference = training_side_detections(module, image, size)
        found = detector(image)
        assert len(found) == len(reference)
        if not len(found):
            continue
        assert found.boxes_xyxy[:, [0, 2]].max() <= image.shape[1] and found.boxes_xyxy[:, [1, 3]].max() <= image.shape[0]
        assert_same_detections(found, reference, box_iou(found.boxes_xyxy, reference[:, :4]))
        compared += len(found)
    assert compared > 0


def test_rect_boxes_are_in_original_pixels(tmp_path):
    """A box the network puts at known input pixels comes back at the right original pixels, for H != W."""
    module = confident_random_module("trim", "gdetect")
    detector = Detector(load_onnx(export_onnx(module, tmp_path / "rect.onnx", image_size=(128, 96)).path, "detect"))
    image = np.zeros((96, 128, 3), np.uint8)
    _, info = detector.preprocess(image)
    assert (info.scale, info.pad_x, info.pad_y) == (0.75, 0.0, 28.0)  # 96 x 128 -> 72 x 96, padded to 128 x 96
    predictions = np.zeros((1, 7, 1), np.float32)
    predictions[0, :4, 0] = [48.0, 64.0, 24.0, 12.0]  # cx, cy, w, h in the 96-wide, 128-high input
    predictions[0, 5, 0] = 0.9
    found = detector.postprocess([predictions], info)
    np.testing.assert_allclose(found.boxes_xyxy[0], [(36 - 0) / 0.75, (58 - 28) / 0.75, (60 - 0) / 0.75, (70 - 28) / 0.75])
    assert found.class_ids.tolist() == [1]


def test_parse_image_size():
    assert parse_image_size(None, 32) is None
    assert parse_image_size(320, 32) == (320, 320)
    assert parse_image_size([256, 320], 32) == (256, 320)
    assert parse_image_size(OmegaConf.create({"s": [480, 640]}).s, 32) == (480, 640)
    assert parse_image_size([240, 320], 16) == (240, 320)
    with pytest.raises(CommandError, match=r"export.imgsz \[240, 320\]: 240 is not a positive multiple of the network's largest stride 32"):
        parse_image_size([240, 320], 32)
    with pytest.raises(CommandError, match="export.imgsz must be one int or"):
        parse_image_size([256, 320, 3], 32)
    with pytest.raises(CommandError, match="export.imgsz must be one int or"):
        parse_image_size("big", 32)
    with pytest.raises(CommandError, match="not a positive multiple"):
        parse_image_size(0, 32)


def test_max_stride_comes_from_the_network():
    assert max_stride(confident_random_module("full", "detect")) == 32
    assert max_stride(confident_random_module("trim", "gdetect")) == 16


def detect_checkpoint(path: Path) -> Path:
    module = confident_random_module("trim", "gdetect")
    checkpoint = {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams), "epoch": 0, "global_step": 0}
    module.on_save_checkpoint(checkpoint)
    torch.save(checkpoint, path)
    return path


def test_vloc_export_imgsz(tmp_path):
    checkpoint = detect_checkpoint(tmp_path / "detect.ckpt")
    loose = "export.tolerance=0.05"  # random boxes reach hundreds of pixels; float32 rounding is ~1e-4 of that
    square = tmp_path / "square.onnx"
    code, _, stderr = inprocess(export_cli.main, [f"ckpt_path={checkpoint}", f"export.out={square}", loose], tmp_path)
    assert code == 0, stderr[-2000:]
    assert load_onnx(square, "detect").input_size == (128, 128)  # default: the training imgsz, square
    rect = tmp_path / "rect.onnx"
    code, _, stderr = inprocess(export_cli.main, [f"ckpt_path={checkpoint}", f"export.out={rect}", "export.imgsz=[96,128]", loose], tmp_path)
    assert code == 0, stderr[-2000:]
    model = load_onnx(rect, "detect")
    assert model.input_size == (96, 128) and json.loads(model.raw_metadata["input_size"]) == [96, 128]
    code, _, stderr = inprocess(export_cli.main, [f"ckpt_path={checkpoint}", f"export.out={tmp_path / 'bad.onnx'}", "export.imgsz=[100,128]"], tmp_path)
    assert code == 2 and "export.imgsz [100, 128]: 100 is not a positive multiple of the network's largest stride 16" in stderr
    assert not (tmp_path / "bad.onnx").exists()


def letterboxed_batch(metas: list[dict], size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Images letterboxed by the runtime to ``size`` (h, w) and their targets [image, cls, cx, cy, w, h] normalised to it."""
    height, width = size
    images, targets = [], []
    for index, meta in enumerate(metas):
        padded, info = letterbox(cv2.imread(meta["path"]), size)
        images.append(torch.from_numpy(np.ascontiguousarray(padded[:, :, ::-1].transpose(2, 0, 1))).float() / 255.0)
        b = meta["boxes_xyxy"] * info.scale + [info.pad_x, info.pad_y, info.pad_x, info.pad_y]
        xywh = np.stack(((b[:, 0] + b[:, 2]) / 2 / width, (b[:, 1] + b[:, 3]) / 2 / height, (b[:, 2] - b[:, 0]) / width, (b[:, 3] - b[:, 1]) / height), 1)
        targets.append(torch.from_numpy(np.concatenate((np.full((len(b), 1), index), meta["class_ids"].reshape(-1, 1), xywh), 1)).float())
    return torch.stack(images), torch.cat(targets)


def toy_fitted_lightv8n(yaml: Path, sizes: list[tuple[int, int]], steps: int = 300):
    """A Lightv8n that really finds the toy rectangles, in seconds: random backbone (BN statistics from the images),
    its prediction convolutions fitted with the training loss to the images letterboxed to each of ``sizes``."""
    from vloc_train.data.detection_datamodule import DetectionDataModule
    from vloc_train.lit.detect import DetectionModule

    torch.manual_seed(0)
    datamodule = DetectionDataModule(str(yaml), imgsz=128, batch_size=6, num_workers=0, validate=False)
    datamodule.setup("fit")
    metas = [datamodule.datasets["val"][i][2] for i in range(len(datamodule.datasets["val"]))]
    module = DetectionModule(num_classes=3, class_names=["red", "green", "blue"], imgsz=128, structure="trim", head="gdetect", channels_last=False)
    batches = [letterboxed_batch(metas, size) for size in sizes]
    calibrate_batchnorm(module, batches[0][0])
    head = module.model.head
    finals = [branch[-1] for branch in (*head.box_branches, *head.class_branches)]
    levels = len(head.box_branches)

    def final_inputs(images: torch.Tensor) -> list[torch.Tensor]:
        captured: dict[int, torch.Tensor] = {}
        hooks = [conv.register_forward_hook(lambda _m, inputs, _o, i=i: captured.__setitem__(i, inputs[0].detach())) for i, conv in enumerate(finals)]
        with torch.no_grad():
            module.model(images)
        for hook in hooks:
            hook.remove()
        return [captured[i] for i in range(len(finals))]

    features = [(final_inputs(images), targets) for images, targets in batches]
    optimiser = torch.optim.Adam([p for conv in finals for p in conv.parameters()], lr=3e-2)
    for _ in range(steps):
        loss = 0.0
        for inputs, targets in features:
            raw = [torch.cat((finals[level](inputs[level]), finals[levels + level](inputs[levels + level])), 1) for level in range(levels)]
            loss = loss + module.criterion(raw, targets)[0]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return module.eval(), metas


def best_matches(found, candidates) -> list[float]:
    """For each box of ``found``, the IoU of its same-class counterpart in ``candidates`` (-1 when there is none)."""
    ious = box_iou(found.boxes_xyxy, candidates.boxes_xyxy)
    return [iou for _, _, iou in match_by_score(ious, found.scores, found.class_ids, candidates.class_ids)]


def test_rect_export_finds_what_the_square_export_finds(tmp_path_factory):
    """A 96 x 128 export of a toy-fitted detector gives the 128 x 128 export's detections (and both the labels).

    The two inputs are padded differently, so a score near the threshold may fall on either side of it: each
    export's detections at 0.5 are looked for among the other's at 0.25."""
    root = tmp_path_factory.mktemp("fitted")
    yaml = make_toy_yolo_dataset(root, {"train": 1, "val": 6})
    module, metas = toy_fitted_lightv8n(yaml, [(128, 128), (96, 128)])
    square_model = load_onnx(export_onnx(module, root / "square.onnx").path, "detect")
    rect_model = load_onnx(export_onnx(module, root / "rect.onnx", image_size=(96, 128)).path, "detect")
    square, square_lenient = Detector(square_model, conf_threshold=0.5), Detector(square_model, conf_threshold=0.25)
    rect, rect_lenient = Detector(rect_model, conf_threshold=0.5), Detector(rect_model, conf_threshold=0.25)
    assert square.input_size == (128, 128) and rect.input_size == (96, 128)
    matched_ious, label_ious, total = [], [], 0
    for meta in metas:
        image = cv2.imread(meta["path"])
        from_square, from_rect = square(image), rect(image)
        total += len(from_square)
        matched_ious += best_matches(from_square, rect_lenient(image)) + best_matches(from_rect, square_lenient(image))
        label_ious += box_iou(from_rect.boxes_xyxy, meta["boxes_xyxy"]).max(1).tolist()
    assert total >= len(metas)  # the fitted model finds the rectangles...
    assert np.median(label_ious) >= 0.9  # ...where they are
    assert min(matched_ious) >= 0.8 and np.mean(matched_ious) >= 0.9, matched_ious
