"""Segmentation heads, the multi-task model and its losses: structure, shapes, reference behaviour."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from vloc_train.losses.iou import paired_iou
from vloc_train.losses.segmentation import SegmentationLoss
from vloc_train.losses.yolov5_detection import YoloV5DetectionLoss
from vloc_train.models.blocks import count_parameters, fuse_model
from vloc_train.models.segmentation import (
    ASPP,
    AdaptiveAvgPool,
    DeepLabV3PlusHead,
    MultiTaskExport,
    PSPHead,
    YoloV5MultiTask,
)
from vloc_train.models.yolov5 import YoloV5


@pytest.mark.parametrize("bins", [1, 2, 3, 6])
@pytest.mark.parametrize("size", [(8, 8), (13, 20), (32, 29)])
def test_export_friendly_adaptive_pool_equals_torch(bins: int, size: tuple[int, int]) -> None:
    x = torch.randn(2, 5, *size)
    assert torch.allclose(AdaptiveAvgPool(bins)(x), F.adaptive_avg_pool2d(x, bins), atol=1e-6)


def test_psp_head_has_bins_1_2_3_6_and_an_auxiliary_head_in_training_only() -> None:
    head = PSPHead(in_channels=64, aux_channels=128, num_classes=4, mid_channels=32)
    assert [branch[0].bins for branch in head.pyramid.branches] == [1, 2, 3, 6]
    assert head.pyramid.out_channels == 64 + 4 * 16
    assert head.classify.dropout.p == 0.1
    stages = [torch.rand(2, 16, 16, 16), torch.rand(2, 32, 8, 8), torch.rand(2, 128, 4, 4), torch.rand(2, 256, 2, 2)]
    pan = [torch.rand(2, 64, 8, 8), torch.rand(2, 128, 4, 4), torch.rand(2, 256, 2, 2)]
    image = torch.rand(2, 3, 64, 64)
    logits, aux = head.train()(stages, pan, image)
    assert logits.shape == aux.shape == (2, 4, 64, 64)
    logits, aux = head.eval()(stages, pan, image)
    assert aux is None


@pytest.mark.parametrize("output_stride, dilations", [(16, (6, 12, 18)), (8, (12, 24, 36))])
def test_deeplab_dilations_follow_output_stride_and_low_level_is_48(output_stride: int, dilations) -> None:
    head = DeepLabV3PlusHead(64, 32, 5, output_stride=output_stride, aspp_channels=32, decoder_channels=32)
    found = tuple(branch.conv.dilation[0] for branch in head.aspp.branches[1:])
    assert found == dilations
    assert head.aspp.branches[0].conv.kernel_size == (1, 1)
    assert head.low_level.conv.out_channels == 48 and head.low_level.conv.kernel_size == (1, 1)
    with pytest.raises(ValueError, match="output_stride must be 8 or 16"):
        DeepLabV3PlusHead(64, 32, 5, output_stride=32)
    assert isinstance(head.aspp, ASPP)


@pytest.mark.parametrize("head", ["psp", "deeplabv3p", "bisenetv2"])
def test_multitask_outputs_and_fused_export_view(head: str) -> None:
    torch.manual_seed(0)
    model = YoloV5MultiTask(seg_classes=4, det_classes=2, scale="n", head=head, head_channels=32)
    image = torch.rand(2, 3, 64, 96)
    outputs = model.train()(image)
    assert outputs["seg"].shape == (2, 4, 64, 96)
    assert [tuple(m.shape) for m in outputs["detect"]] == [(2, 3, 8, 12, 7), (2, 3, 4, 6, 7), (2, 3, 2, 3, 7)]
    assert ("aux" in outputs) == (head == "psp")
    model.eval()
    with torch.no_grad():
        reference = model(image)
        exported = MultiTaskExport(fuse_model(model))(image)
    assert torch.allclose(exported[0], reference["detect"], atol=1e-4)
    assert torch.allclose(exported[1], reference["seg"], atol=1e-4)


def test_multitask_trunk_is_yolov5s_and_modes_switch_parts_off() -> None:
    multitask = YoloV5MultiTask(seg_classes=12, det_classes=80, scale="s", head="psp")
    detector = YoloV5(num_classes=80, scale="s")
    trunk = count_parameters(multitask.backbone) + count_parameters(multitask.neck) + count_parameters(multitask.detect)
    assert trunk == count_parameters(detector) == 7_235_389
    assert YoloV5MultiTask(seg_classes=3, det_classes=0, scale="n").detect is None
    assert YoloV5MultiTask(seg_classes=0, det_classes=3, scale="n").segment is None
    with pytest.raises(ValueError, match="enable at least one task"):
        YoloV5MultiTask(0, 0)
    with pytest.raises(ValueError, match="unknown segmentation head 'unet'"):
        YoloV5MultiTask(3, 0, head="unet")


def test_segmentation_loss_ignores_void_and_weights_aux() -> None:
    logits = torch.randn(2, 3, 4, 4)
    aux = torch.randn(2, 3, 4, 4)
    target = torch.randint(0, 3, (2, 4, 4))
    target[:, 0] = 255
    loss, parts = SegmentationLoss(255, aux_weight=0.4)(logits, target, aux)
    main = F.cross_entropy(logits, target, ignore_index=255)
    assert torch.allclose(parts["seg"], main)
    assert torch.allclose(loss, main + 0.4 * F.cross_entropy(aux, target, ignore_index=255))


def _detection_setup(box_loss: str = "giou"):
    torch.manual_seed(0)
    model = YoloV5(num_classes=3, scale="n")
    loss = YoloV5DetectionLoss(3, model.detect.anchors, model.detect.strides, box_loss)
    return model, loss


def test_anchor_matching_by_shape_ratio_and_neighbour_cells() -> None:
    _, loss = _detection_setup()
    # one 40x30 px box centred at (98, 58) in a 128x128 image; level P3 (stride 8, 16x16 grid)
    targets = torch.tensor([[0, 1, 98 / 128, 58 / 128, 40 / 128, 30 / 128]])
    matches = loss._match(targets, 0, 16, 16, 128, 128, 3)
    image_index, anchor_index, cell_y, cell_x, box_target, class_target, anchor_wh = matches
    # P3 anchors (10,13) (16,30) (33,23) px: ratios to 40x30 are 4.0, 2.5, 1.3 -> the first is rejected (< 4 needed)
    assert set(anchor_index.tolist()) == {1, 2}
    # centre (12.25, 7.25) in cells: its own cell (12, 7) plus the left (11, 7) and upper (12, 6) neighbours
    cells = {(int(x), int(y)) for x, y in zip(cell_x, cell_y)}
    assert cells == {(12, 7), (11, 7), (12, 6)}
    assert (class_target == 1).all() and (image_index == 0).all()
    assert torch.all((box_target[:, :2] >= -0.5) & (box_target[:, :2] <= 1.5))  # offsets reachable by 2*sigmoid-0.5
    # a 300 px box matches nothing on P3 (all ratios > 4)
    assert loss._match(torch.tensor([[0, 0, 0.5, 0.5, 2.3, 2.3]]), 0, 16, 16, 128, 128, 3) is None


@pytest.mark.parametrize("box_loss", ["giou", "ciou"])
def test_detection_loss_trains_down_and_uses_the_chosen_iou(box_loss: str) -> None:
    model, loss = _detection_setup(box_loss)
    assert loss.box_loss == box_loss
    targets = torch.tensor([[0, 1, 0.5, 0.5, 0.3, 0.2], [1, 2, 0.25, 0.7, 0.15, 0.1]])
    image = torch.rand(2, 3, 96, 96)
    optimiser = torch.optim.SGD(model.parameters(), lr=0.02, momentum=0.9)
    first = None
    for _ in range(12):
        total, parts = loss(model(image), targets, (96, 96))
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
        first = first if first is not None else float(total)
        assert set(parts) == {"box", "obj", "cls"}
    assert float(total) < first
    with pytest.raises(ValueError, match="unknown box loss 'wiou'"):
        YoloV5DetectionLoss(3, model.detect.anchors, model.detect.strides, "wiou")


def test_giou_reference_value_used_by_the_loss() -> None:
    # REFERENCE.md: GIoU = IoU - |C \\ (A u B)| / |C|; [0,0,2,2] vs [1,1,3,3]: IoU 1/7, C = 9, union 7
    value = paired_iou(torch.tensor([[0.0, 0, 2, 2]]), torch.tensor([[1.0, 1, 3, 3]]), "giou")
    assert value.item() == pytest.approx(1 / 7 - 2 / 9, abs=1e-6)
