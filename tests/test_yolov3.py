"""YOLOv3 (seed 001): Darknet-53 structure, the published size, shapes, and the detection family switch.

Published figures (REFERENCE.md "Added for the systems"): Darknet-53 is 52 convolutions with residual
blocks 1-2-8-8-4; the FPN head has three levels at strides 8/16/32 with the COCO anchors; about 61.9 M
parameters at 80 classes. GFLOPs at 640 are counted as in tests/test_table4_models.py (fused network,
2 FLOPs per multiply-add, decoding included); darknet's 65.86 BFLOPs at 416 scale to 155.9 at 640.
"""

from __future__ import annotations

import pytest
import torch
from test_table4_models import gflops_at_640
from torch import nn

from vloc_train.lit.detect import DetectionModule
from vloc_train.models.blocks import count_parameters, fuse_model
from vloc_train.models.yolov3 import YOLOV3_ANCHORS, Darknet53, DarknetResidual, YoloV3


def _convolutions(module: nn.Module) -> int:
    return sum(isinstance(layer, nn.Conv2d) for layer in module.modules())


def test_darknet53_has_52_convolutions_and_residual_blocks_1_2_8_8_4():
    backbone = Darknet53()
    assert _convolutions(backbone) == 52
    blocks = [sum(isinstance(layer, DarknetResidual) for layer in stage) for stage in backbone.stages]
    assert blocks == [1, 2, 8, 8, 4]
    c3, c4, c5 = backbone(torch.zeros(1, 3, 256, 256))
    assert c3.shape == (1, 256, 32, 32) and c4.shape == (1, 512, 16, 16) and c5.shape == (1, 1024, 8, 8)


def test_yolov3_size_matches_the_published_figure():
    model = YoloV3(80)
    assert _convolutions(model) == 75  # darknet's yolov3.cfg: 52 backbone + 23 head convolutions
    assert count_parameters(model) == 61_949_149
    assert round(count_parameters(model) / 1e6, 1) == 61.9
    assert count_parameters(fuse_model(YoloV3(80))) == 61_922_845
    assert gflops_at_640(YoloV3(80)) == pytest.approx(155.9, rel=0.02)


def test_yolov3_levels_strides_and_anchors():
    model = YoloV3(5).eval()
    raw = model(torch.zeros(2, 3, 320, 256))
    assert [tuple(level.shape) for level in raw] == [(2, 3, 40, 32, 10), (2, 3, 20, 16, 10), (2, 3, 10, 8, 10)]
    assert model.strides == (8, 16, 32)
    assert torch.allclose(model.head.anchors.reshape(3, 6) if model.head.anchors.dim() > 1 else model.head.anchors,
                          torch.tensor(YOLOV3_ANCHORS, dtype=torch.float32).reshape(3, 6))
    decoded = model.predict(torch.zeros(1, 3, 320, 256))
    assert decoded.shape == (1, 4 + 5, 3 * (40 * 32 + 20 * 16 + 10 * 8))


def test_detection_module_builds_yolov3_with_the_anchor_loss():
    module = DetectionModule(num_classes=3, architecture="yolov3", scale="full", box_loss="ciou")
    assert isinstance(module.model, YoloV3)
    images = torch.rand(2, 3, 128, 128)
    targets = torch.tensor([[0, 1, 0.5, 0.5, 0.2, 0.3], [1, 2, 0.3, 0.6, 0.1, 0.1]])
    loss, parts = module.criterion(module.model(images), targets)
    assert torch.isfinite(loss) and loss.item() > 0
