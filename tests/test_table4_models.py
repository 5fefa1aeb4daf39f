"""Seed 002 Table 4 baselines (YOLOv3-tiny, YOLOv5n, YOLOv6n, YOLOv7-tiny) against their published sizes,
fusion, shapes, the DetectionModule architecture switch, and ONNX + runtime parity for an anchor-based head.

Published figures (REFERENCE.md, nc = 80, 640 x 640): YOLOv3-tiny 8.85M / 13.2 GFLOPs, YOLOv5n
1.87M / 4.5, YOLOv6n 4.7M / 11.4, YOLOv7-tiny 6.2M / 13.8. GFLOPs are counted as for YOLOv8n's
8.74 (vloc_train.run.cost: torch's FlopCounterMode, 2 FLOPs per multiply-add, fused network,
decoding included), here on the meta device so no arithmetic runs.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from detection_toy import assert_same_detections, calibrate_batchnorm, make_toy_yolo_dataset
from torch import nn
from torch.utils.flop_counter import FlopCounterMode
from vloc_runtime.detection import Detector, LetterboxInfo, box_iou, unletterbox_boxes
from vloc_runtime.model import load_onnx
from vloc_runtime.subcommands import CommandError

from vloc_train.data.detection_datamodule import DetectionDataModule
from vloc_train.export.onnx_export import export_onnx, verify_onnx
from vloc_train.lit.detect import DetectionModule
from vloc_train.losses.detection import DetectionLoss
from vloc_train.models.blocks import count_parameters, fuse_model
from vloc_train.models.detectors import build_detector
from vloc_train.models.yolov3_tiny import YoloV3Tiny
from vloc_train.models.yolov5 import AnchorDetectHead, YoloV5, YoloV5Detector
from vloc_train.models.yolov6 import RepVGGBlock, YoloV6, anchor_aided_parameters
from vloc_train.models.yolov7_tiny import YoloV7Tiny
from vloc_train.models.yolov8 import DecodedDetector, build_yolov8


def gflops_at_640(model: nn.Module) -> float:
    """GFLOPs of the fused export network at 640 x 640, counted on the meta device."""
    network = DecodedDetector(fuse_model(model)).to("meta")
    counter = FlopCounterMode(display=False)
    with counter, torch.no_grad():
        network(torch.zeros(1, 3, 640, 640, device="meta"))
    return counter.get_total_flops() / 1e9


def test_yolov3_tiny_size_matches_reference():
    model = YoloV3Tiny(80)
    assert count_parameters(model) == 8_852_366  # BatchNorm unfused
    fused = count_parameters(fuse_model(model))
    assert fused == 8_849_182  # ultralytics/yolov3's fused summary for yolov3-tiny
    assert (
        round(fused / 1e6, 2) == 8.85 and round(8_852_366 / 1e6, 2) == 8.85
    )  # either convention gives 8.85M
    assert gflops_at_640(YoloV3Tiny(80)) == pytest.approx(13.2, rel=0.02)


def test_yolov5n_detector_size_matches_reference():
    model = YoloV5Detector(80, "n")
    assert count_parameters(model) == count_parameters(YoloV5(80, "n")) == 1_872_157
    assert round(count_parameters(model) / 1e6, 2) == 1.87
    assert gflops_at_640(model) == pytest.approx(4.5, rel=0.02)


def test_yolov6n_size_matches_reference_in_its_convention():
    # YOLOv6's README: "Params and FLOPs of YOLOv6 are estimated on deployed models", i.e. every
    # RepVGG block fused to one 3x3 convolution. The released v3.0 checkpoints also keep the
    # anchor-aided training branches (idle at inference, not built here) in the model they count:
    # with those, 4,704,144 = 4.7M; the deployed network alone is 4,646,940 (4.65M).
    model = YoloV6(80, "n")
    assert count_parameters(model) == 5_058_236  # training graph (three branches per RepVGG block)
    fused = count_parameters(fuse_model(model))
    assert fused == 4_646_940
    assert not any(isinstance(m, nn.BatchNorm2d) for m in model.modules())
    aided = anchor_aided_parameters(80, model.head_channels)
    assert aided == 57_204
    assert round((fused + aided) / 1e6, 1) == 4.7
    assert gflops_at_640(YoloV6(80, "n")) == pytest.approx(11.4, rel=0.02)


def test_yolov7_tiny_size_matches_reference():
    model = YoloV7Tiny(80)
    fused = count_parameters(fuse_model(model))
    assert fused == 6_219_709  # the deploy graph's count (YOLOv7's model summary for yolov7-tiny)
    assert round(fused / 1e6, 1) == 6.2 and round(count_parameters(YoloV7Tiny(80)) / 1e6, 1) == 6.2
    assert gflops_at_640(YoloV7Tiny(80)) == pytest.approx(13.8, rel=0.02)


def _randomise_batchnorm(model: nn.Module) -> None:
    torch.manual_seed(0)
    for module in model.modules():
        if isinstance(module, nn.BatchNorm2d):
            module.running_mean.uniform_(-0.3, 0.3)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-0.2, 0.2)


@pytest.mark.parametrize("in_channels, out_channels, stride", [(8, 8, 1), (8, 16, 1), (8, 16, 2)])
def test_repvgg_block_fuses_to_one_equivalent_convolution(in_channels, out_channels, stride):
    block = RepVGGBlock(in_channels, out_channels, stride)
    assert (block.identity is not None) == (in_channels == out_channels and stride == 1)
    _randomise_batchnorm(block)
    block.eval()
    image = torch.randn(2, in_channels, 12, 12)
    with torch.no_grad():
        reference = block(image)
        block.fuse()
        fused = block(image)
    assert block.dense is None and block.pointwise is None and block.identity is None
    assert isinstance(block.fused, nn.Conv2d) and block.fused.kernel_size == (3, 3)
    assert count_parameters(block) == out_channels * in_channels * 9 + out_channels
    assert torch.allclose(reference, fused, atol=1e-5)


@pytest.mark.parametrize(
    "architecture, scale",
    [("yolov3_tiny", "tiny"), ("yolov5", "n"), ("yolov6", "n"), ("yolov7_tiny", "tiny")],
)
def test_fused_equals_unfused(architecture, scale):
    model = build_detector(architecture, 5, scale, reg_max=0)
    _randomise_batchnorm(model)
    model.eval()
    image = torch.rand(1, 3, 96, 128)
    with torch.no_grad():
        reference = model.predict(image)
        fused = fuse_model(model).predict(image)
    assert torch.allclose(reference, fused, atol=1e-3, rtol=1e-4)


@pytest.mark.parametrize(
    "architecture, scale, strides, channels",
    [
        ("yolov3_tiny", "tiny", (16, 32), 3 * 10),
        ("yolov5", "n", (8, 16, 32), 3 * 10),
        ("yolov6", "n", (8, 16, 32), 4 + 5),
        ("yolov7_tiny", "tiny", (8, 16, 32), 3 * 10),
    ],
)
def test_output_shapes_and_strides(architecture, scale, strides, channels):
    model = build_detector(architecture, 5, scale, reg_max=0).eval()
    assert tuple(model.strides) == strides
    with torch.no_grad():
        raw = model(torch.rand(2, 3, 64, 128))
        decoded = model.head.decode(raw)
    sizes = [(64 // s, 128 // s) for s in strides]
    if architecture == "yolov6":
        assert [tuple(x.shape) for x in raw] == [(2, channels, h, w) for h, w in sizes]
        anchors = sum(h * w for h, w in sizes)
    else:
        assert [tuple(x.shape) for x in raw] == [(2, 3, h, w, 10) for h, w in sizes]
        anchors = 3 * sum(h * w for h, w in sizes)
    assert decoded.shape == (2, 4 + 5, anchors)
    assert torch.all((decoded[:, 4:] >= 0) & (decoded[:, 4:] <= 1))


def test_anchor_head_multiplies_objectness_into_class_scores():
    head = AnchorDetectHead(2, (4,), anchors=((10, 20, 30, 40, 50, 60),), strides=(8,))
    raw = torch.zeros(1, 3, 2, 2, 7)
    raw[..., 4] = 2.0  # objectness logit
    raw[..., 5] = -1.0  # class 0 logit, class 1 stays 0
    decoded = head.decode([raw])  # (1, 4 + 2, 12)
    objectness = torch.sigmoid(torch.tensor(2.0))
    assert torch.allclose(decoded[0, 4], objectness * torch.sigmoid(torch.tensor(-1.0)))
    assert torch.allclose(decoded[0, 5], objectness * 0.5)
    assert torch.allclose(decoded[0, :2, 0], torch.tensor([4.0, 4.0])) and torch.allclose(
        decoded[0, 2:4, 0], torch.tensor([10.0, 20.0])
    )


def test_yolov6_direct_distances_decode_and_train():
    model = YoloV6(3, "n", reg_max=0)
    loss = DetectionLoss(3, model.strides, reg_max=0, topk=13, assigner_alpha=1.0, assigner_beta=6.0)
    targets = torch.tensor([[0, 1, 0.5, 0.5, 0.4, 0.4], [1, 2, 0.3, 0.3, 0.2, 0.3]])
    total, parts = loss(model(torch.rand(2, 3, 64, 64)), targets)
    total.backward()
    assert torch.isfinite(total) and parts[0] > 0 and parts[2] == 0  # no DFL term without bins
    assert model.head.box_preds[0].weight.grad is not None
    # initial box bias 1: every box is 2 x 2 cells around its anchor
    with torch.no_grad():
        decoded = model.eval().predict(torch.rand(1, 3, 64, 64))
    assert torch.allclose(decoded[0, 2, :64], torch.full((64,), 16.0), atol=1e-4)  # stride 8: w = 2 cells


@pytest.mark.parametrize(
    "architecture, scale, extra, part_names",
    [
        ("yolov3_tiny", "tiny", {}, ("box_loss", "obj_loss", "cls_loss")),
        ("yolov5", "n", {}, ("box_loss", "obj_loss", "cls_loss")),
        ("yolov6", "n", {"reg_max": 0, "box_loss": "giou"}, ("box_loss", "cls_loss", "dfl_loss")),
        ("yolov7_tiny", "tiny", {}, ("box_loss", "obj_loss", "cls_loss")),
    ],
)
def test_detection_module_trains_every_architecture(architecture, scale, extra, part_names):
    torch.manual_seed(0)
    module = DetectionModule(num_classes=3, imgsz=64, architecture=architecture, scale=scale, **extra)
    assert module.criterion.part_names == part_names
    images = torch.rand(2, 3, 64, 64)
    targets = torch.tensor([[0, 1, 0.5, 0.5, 0.4, 0.4], [1, 2, 0.3, 0.3, 0.2, 0.3]])
    total, parts = module.criterion(module(images), targets)
    total.backward()
    assert torch.isfinite(total) and total > 0 and parts.shape == (3,)
    assert sum(p.grad is not None for p in module.model.parameters()) > 0.9 * len(
        list(module.model.parameters())
    )
    module.eval()
    with torch.no_grad():
        found = module.predict_images(images)
    assert len(found) == 2 and all(f.shape[1] == 6 for f in found)
    description = json.loads(module.export_metadata()["architecture"])
    assert description["family"] == architecture


def test_default_architecture_is_the_yolov8_module_of_before():
    module = DetectionModule(num_classes=13)
    assert module.hparams.architecture == "yolov8"
    old_model = build_yolov8(13)
    assert [k for k in module.model.state_dict()] == list(old_model.state_dict())
    assert [k for k in module.criterion.state_dict()] == list(
        DetectionLoss(13, old_model.strides).state_dict()
    )
    assert count_parameters(module.model) == count_parameters(old_model)
    assert module.criterion.part_names == ("box_loss", "cls_loss", "dfl_loss")
    assert json.loads(module.export_metadata()["architecture"]) == {
        "family": "yolov8", "scale": "n", "head": "detect", "structure": "full", "trim_heads": "12_15", "box_loss": "ciou",
    }  # fmt: skip


@pytest.mark.parametrize(
    "options, message",
    [
        (
            {"architecture": "yolov9"},
            "model.architecture 'yolov9' .*allowed: yolov8, yolov3, yolov3_tiny, yolov5, yolov6, yolov7_tiny",
        ),
        (
            {"architecture": "yolov6", "head": "gdetect"},
            "model.head 'gdetect' does not apply for architecture yolov6; allowed: detect",
        ),
        (
            {"architecture": "yolov7_tiny", "structure": "trim", "scale": "tiny"},
            "model.structure 'trim' .*yolov7_tiny; allowed: full",
        ),
        (
            {"architecture": "yolov3_tiny"},
            "model.scale 'n' does not apply for architecture yolov3_tiny; allowed: tiny",
        ),
        ({"architecture": "yolov5", "box_loss": "wiou_v3"}, "model.box_loss 'wiou_v3' .*allowed: giou, ciou"),
        ({"architecture": "yolov6", "reg_max": 1}, "model.reg_max 1 .*yolov6; allowed: 0"),
        (
            {"head": "fancy"},
            "model.head 'fancy' does not apply for architecture yolov8; allowed: detect, gdetect",
        ),
    ],
)
def test_bad_architecture_options_are_refused_with_choices(options, message):
    with pytest.raises(CommandError, match=message):
        DetectionModule(num_classes=3, imgsz=64, **options)


# ---------------------------------------------------------------------------------- runtime parity
CONF = 0.5


def confident_random_anchor_module() -> DetectionModule:
    """A random YOLOv7-tiny whose scores spread widely (NMS has real work), BatchNorm statistics from one batch."""
    torch.manual_seed(3)
    module = DetectionModule(num_classes=3, class_names=["red", "green", "blue"], imgsz=128, architecture="yolov7_tiny", scale="tiny",
                             conf_threshold=CONF)  # fmt: skip
    for predictor in module.model.head.predictors:
        torch.nn.init.normal_(predictor.weight, std=0.05)
        torch.nn.init.zeros_(predictor.bias)
    return calibrate_batchnorm(module, torch.rand(4, 3, 128, 128))


def test_runtime_detections_equal_training_predictions_for_an_anchor_head(tmp_path):
    toy = make_toy_yolo_dataset(tmp_path / "toy", {"train": 2, "val": 4})
    module = confident_random_anchor_module()
    path = export_onnx(module, tmp_path / "model.onnx").path
    # pixels: anchor-based widths reach 4 x 373 px at the P5 level, so float32 rounding alone is ~1e-4 there
    assert verify_onnx(module, path, batches=1, batch_size=2) < 0.1
    model = load_onnx(path, "detect")
    assert model.metadata["strides"] == [8, 16, 32]
    assert json.loads(json.dumps(model.metadata["architecture"]))["family"] == "yolov7_tiny"
    detector = Detector(model)
    datamodule = DetectionDataModule(str(toy), imgsz=128, batch_size=2, num_workers=0, validate=False)
    datamodule.setup("fit")
    compared = 0
    for image_tensor, _, meta in (datamodule.datasets["val"][i] for i in range(4)):
        with torch.no_grad():
            reference = (
                module.predict_images(image_tensor[None], conf_threshold=CONF)[0].numpy().astype(np.float64)
            )
        reference_boxes = unletterbox_boxes(reference[:, :4], LetterboxInfo(*meta["letterbox"]))
        found = detector(cv2.imread(meta["path"]))
        assert len(found) == len(reference)
        if len(found):
            ious = box_iou(found.boxes_xyxy, reference_boxes)
            # boxes clipped flat at the image border have no area (IoU 0 even with themselves): compare corners
            same_corners = np.abs(found.boxes_xyxy[:, None, :] - reference_boxes[None, :, :]).max(-1) < 1e-2
            ious[same_corners] = 1.0
            assert_same_detections(found, reference, ious)
        compared += len(found)
    assert compared > 0  # the test compared real detections


def test_table4_script_keeps_untrained_rows(tmp_path):
    import importlib.util

    from vloc_train.run.spine import CONFIG_DIR

    spec = importlib.util.spec_from_file_location(
        "table4_baselines", CONFIG_DIR.parent / "scripts" / "table4_baselines.py"
    )
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.json").write_text(
        json.dumps({"experiment": "yolov6n_cpu", "test/map50": 0.5, "test/map50_95": 0.25, "params": 1})
    )
    timing = {"latency_ms_pre": 1.0, "latency_ms_infer": 10.0, "latency_ms_post": 1.0, "fps": 83.3}
    bench_row = {
        "model": "yolov7_tiny",
        "imgsz": [320, 320],
        "params": 6_000_000,
        "params_fused": 5_990_000,
        "gflops": 3.4,
        "size_mb": 24.0,
    }
    (tmp_path / "bench.json").write_text(
        json.dumps({"rows": [{**bench_row, "torch": timing, "onnxruntime": timing}]})
    )
    out = tmp_path / "table4.md"
    assert script.main([str(run), "--bench", str(tmp_path / "bench.json"), "--out", str(out)]) == 0
    lines = {
        line.split(" | ")[0].lstrip("| "): line
        for line in out.read_text().splitlines()
        if line.startswith("| Y") or line.startswith("| L")
    }
    assert set(lines) == {"YOLOv3-tiny", "YOLOv5n", "YOLOv6n", "YOLOv7-tiny", "YOLOv8n", "Lightv8n"}
    assert "0.500" in lines["YOLOv6n"] and "not trained" not in lines["YOLOv6n"]
    assert (
        "not trained" in lines["YOLOv7-tiny"]
        and "6.00" in lines["YOLOv7-tiny"]
        and "83.3" in lines["YOLOv7-tiny"]
    )
