"""Segmentation heads, the multi-task model and its losses: structure, shapes, reference behaviour.

The structure tests check each head against its paper (REFERENCE.md, "Segmentation heads"):
PSPNet (Zhao et al. 2017), DeepLabV3+ (Chen et al. 2018), BiSeNetV2 (Yu et al. 2021). Parameter
counts are asserted both as recorded totals and against layer-by-layer arithmetic from the
papers' tables, so a changed width or a missing block fails either way.
"""

from __future__ import annotations

import onnx
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from vloc_train.export.onnx_export import export_onnx
from vloc_train.lit.segment import SegmentationModule
from vloc_train.losses.iou import paired_iou
from vloc_train.losses.segmentation import SegmentationLoss
from vloc_train.losses.yolov5_detection import YoloV5DetectionLoss
from vloc_train.models.bisenetv2 import BOOSTER_POSITIONS, BiSeNetV2Head, ContextEmbedding, GatherExpand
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

SEG_CLASSES = 12  # the synthetic segmentation set
PAPER_WIDTHS = {"psp": 512, "deeplabv3p": 256, "bisenetv2": 1024}


def _conv(cin: int, cout: int, kernel: int = 1, groups: int = 1, bn: bool = True, bias: bool = False) -> int:
    """Parameters of a conv layer (+ BatchNorm scale and shift), from its shape alone."""
    return kernel * kernel * (cin // groups) * cout + (2 * cout if bn else 0) + (cout if bias else 0)


def _classifier(cin: int, mid: int, classes: int) -> int:
    """3x3 conv-BN-ReLU -> dropout -> 1x1 classifier with bias."""
    return _conv(cin, mid, 3) + _conv(mid, classes, 1, bn=False, bias=True)


def _yolov5s(head: str, det_classes: int = 5, **kwargs) -> YoloV5MultiTask:
    torch.manual_seed(0)
    return YoloV5MultiTask(SEG_CLASSES, det_classes, "s", head, PAPER_WIDTHS[head], **kwargs)


def _input_shapes(module: nn.Module, network: nn.Module, image: torch.Tensor) -> list[tuple[int, ...]]:
    """Shapes of the inputs ``module`` receives in one forward pass of ``network``."""
    seen: list[tuple[int, ...]] = []
    handle = module.register_forward_hook(lambda _m, inputs, _o: seen.append(tuple(inputs[0].shape)))
    with torch.no_grad():
        network(image)
    handle.remove()
    return seen


@pytest.mark.parametrize("bins", [1, 2, 3, 6])
@pytest.mark.parametrize("size", [(8, 8), (13, 20), (32, 29)])
def test_export_friendly_adaptive_pool_equals_torch(bins: int, size: tuple[int, int]) -> None:
    x = torch.randn(2, 5, *size)
    assert torch.allclose(AdaptiveAvgPool(bins)(x), F.adaptive_avg_pool2d(x, bins), atol=1e-6)


# ---------------------------------------------------------------- PSPNet
def test_psp_head_has_bins_1_2_3_6_the_paper_width_and_an_auxiliary_head_in_training_only() -> None:
    model = _yolov5s("psp")
    head = model.segment
    # P3 of yolov5s: 128 channels at stride 8; pyramid branches 1x1 conv BN ReLU to 128 / 4 = 32 (PSPNet's 1/N)
    assert [branch[0].bins for branch in head.pyramid.branches] == [1, 2, 3, 6]
    for branch in head.pyramid.branches:
        conv = branch[1]
        assert conv.conv.kernel_size == (1, 1) and (conv.conv.in_channels, conv.conv.out_channels) == (128, 32)
        assert isinstance(conv.bn, nn.BatchNorm2d) and isinstance(conv.act, nn.ReLU)
    assert head.pyramid.out_channels == 128 + 4 * 32
    # concat -> 3x3 conv 512 wide (the original's) -> dropout 0.1 -> 1x1 classifier
    assert head.classify.conv.conv.kernel_size == (3, 3)
    assert (head.classify.conv.conv.in_channels, head.classify.conv.conv.out_channels) == (256, 512)
    assert head.classify.dropout.p == 0.1
    assert head.classify.classifier.kernel_size == (1, 1) and head.classify.classifier.out_channels == SEG_CLASSES
    # auxiliary head on the stride-16 stage (256 channels), a quarter of it wide
    assert (head.auxiliary.conv.conv.in_channels, head.auxiliary.conv.conv.out_channels) == (256, 64)
    image = torch.rand(2, 3, 64, 96)
    assert _input_shapes(head.pyramid, model.eval(), image) == [(2, 128, 8, 12)]
    assert _input_shapes(head.auxiliary, model.train(), image) == [(2, 256, 4, 6)]
    outputs = model.train()(image)
    assert outputs["seg"].shape == outputs["aux"]["aux"].shape == (2, SEG_CLASSES, 64, 96)
    assert set(model.eval()(image)) == {"detect", "seg"}


def test_psp_width_is_a_constructor_argument_and_pooling_matches_the_reference() -> None:
    torch.manual_seed(0)
    head = PSPHead(in_channels=64, aux_channels=128, num_classes=4, mid_channels=48).eval()
    assert head.classify.conv.conv.out_channels == 48
    assert PSPHead(64, 128, 4).classify.conv.conv.out_channels == 512  # the paper's width is the default
    # pyramid pooling = concat(x, upsample(1x1 conv(adaptive average pool(x)))) for each bin, torch's pooling as reference
    x = torch.rand(2, 64, 13, 20)
    with torch.no_grad():
        expected = [x] + [F.interpolate(branch[1](F.adaptive_avg_pool2d(x, bins)), size=(13, 20), mode="bilinear",
                                        align_corners=False) for branch, bins in zip(head.pyramid.branches, (1, 2, 3, 6))]
        assert torch.allclose(head.pyramid(x), torch.cat(expected, dim=1), atol=1e-5)
    stages = [torch.rand(2, 16, 16, 16), torch.rand(2, 32, 8, 8), torch.rand(2, 128, 4, 4), torch.rand(2, 256, 2, 2)]
    pan = [torch.rand(2, 64, 8, 8), torch.rand(2, 128, 4, 4), torch.rand(2, 256, 2, 2)]
    logits, aux = head.train()(stages, pan, torch.rand(2, 3, 64, 64))
    assert logits.shape == aux["aux"].shape == (2, 4, 64, 64)
    assert head.eval()(stages, pan, torch.rand(2, 3, 64, 64))[1] == {}
    assert PSPHead(64, 128, 4, auxiliary=False).auxiliary is None


# ---------------------------------------------------------------- DeepLabV3+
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


@pytest.mark.parametrize("output_stride, dilations, high_channels", [(16, (6, 12, 18), 256), (8, (12, 24, 36), 128)])
def test_deeplab_on_yolov5s_reads_the_output_stride_map_and_the_stride4_stage(output_stride: int, dilations,
                                                                                high_channels: int) -> None:
    model = _yolov5s("deeplabv3p", output_stride=output_stride)
    head = model.segment
    assert [b.conv.kernel_size for b in head.aspp.branches] == [(1, 1), (3, 3), (3, 3), (3, 3)]
    assert tuple(b.conv.dilation[0] for b in head.aspp.branches[1:]) == dilations
    assert all(b.conv.in_channels == high_channels and b.conv.out_channels == 256 for b in head.aspp.branches)
    assert head.aspp.image_pool.conv.out_channels == 256
    assert head.aspp.project.conv.in_channels == 5 * 256 and head.aspp.project.conv.out_channels == 256
    # low level: yolov5s's stride-4 stage (64 channels) -> 1x1 -> 48; decoder 256 + 48 -> 3x3 256 -> 3x3 256
    assert (head.low_level.conv.in_channels, head.low_level.conv.out_channels) == (64, 48)
    assert [layer.conv.in_channels for layer in head.decoder] == [256 + 48, 256]
    assert [layer.conv.kernel_size for layer in head.decoder] == [(3, 3), (3, 3)]
    image = torch.rand(1, 3, 64, 96)
    assert _input_shapes(head.aspp, model.eval(), image) == [(1, high_channels, 64 // output_stride, 96 // output_stride)]
    assert _input_shapes(head.low_level, model, image) == [(1, 64, 16, 24)]
    outputs = model.train()(image.expand(2, -1, -1, -1))
    assert "aux" not in outputs and outputs["seg"].shape == (2, SEG_CLASSES, 64, 96)


# ---------------------------------------------------------------- BiSeNetV2
def test_bisenetv2_detail_branch_is_three_stages_of_3x3_convs_64_64_128() -> None:
    head = _yolov5s("bisenetv2").segment
    stages = head.detail.stages
    assert [[layer.conv.out_channels for layer in stage] for stage in stages] == [[64, 64], [64, 64, 64], [128, 128, 128]]
    assert [[layer.conv.stride[0] for layer in stage] for stage in stages] == [[2, 1], [2, 1, 1], [2, 1, 1]]
    assert all(layer.conv.kernel_size == (3, 3) and isinstance(layer.act, nn.ReLU) for stage in stages for layer in stage)
    assert stages[0][0].conv.in_channels == 3  # the detail branch reads the image
    assert tuple(head.detail(torch.rand(1, 3, 64, 96)).shape) == (1, 128, 8, 12)


def test_bisenetv2_semantic_branch_stem_ge_layers_and_context_embedding_with_its_final_3x3_conv() -> None:
    head = _yolov5s("bisenetv2").segment.eval()
    semantic = head.semantic
    assert semantic.channels == (16, 32, 64, 128)
    # stem: 3x3/2 conv 16 -> [1x1 to 8 -> 3x3/2 to 16] beside a 3x3/2 max pool -> concat 32 -> 3x3 conv 16
    stem = semantic.stem
    assert (stem.conv.conv.in_channels, stem.conv.conv.out_channels, stem.conv.conv.stride) == (3, 16, (2, 2))
    assert [layer.conv.out_channels for layer in stem.left] == [8, 16] and stem.left[1].conv.stride == (2, 2)
    assert isinstance(stem.right, nn.MaxPool2d) and stem.right.stride == 2
    assert (stem.merge.conv.in_channels, stem.merge.conv.out_channels) == (32, 16)
    # GE layers: S3 (32) and S4 (64) one stride-2 + one stride-1, S5 (128) one stride-2 + three stride-1; expansion 6
    layers = {"s3": semantic.s3, "s4": semantic.s4, "s5": semantic.s5}
    assert {name: [ge.stride for ge in stage] for name, stage in layers.items()} == {"s3": [2, 1], "s4": [2, 1], "s5": [2, 1, 1, 1]}
    for stage, width, previous in zip(layers.values(), (32, 64, 128), (16, 32, 64)):
        first = stage[0]
        assert isinstance(first, GatherExpand) and first.project.conv.out_channels == width
        # stride 2: expanding depthwise 3x3/2 then a second depthwise 3x3; shortcut depthwise 3x3/2 + 1x1
        assert [(c.conv.groups, c.conv.out_channels, c.conv.stride[0]) for c in first.expand] == [
            (previous, 6 * previous, 2), (6 * previous, 6 * previous, 1)]
        assert [c.conv.groups for c in first.shortcut] == [previous, 1]
        for ge in stage[1:]:
            assert [(c.conv.groups, c.conv.out_channels) for c in ge.expand] == [(width, 6 * width)]
            assert isinstance(ge.shortcut, nn.Identity)
    # context embedding: GAP -> BN -> 1x1 conv -> add -> the final 3x3 conv (Conv-BN-ReLU, 128 -> 128)
    context = semantic.context
    assert isinstance(context, ContextEmbedding) and isinstance(context.pool_norm, nn.BatchNorm2d)
    assert context.pool_conv.conv.kernel_size == (1, 1)
    assert context.final.conv.kernel_size == (3, 3) and (context.final.conv.in_channels, context.final.conv.out_channels) == (128, 128)
    assert isinstance(context.final.bn, nn.BatchNorm2d) and isinstance(context.final.act, nn.ReLU)
    x = torch.randn(2, 128, 2, 3)
    with torch.no_grad():
        embedded = x + context.pool_conv(context.pool_norm(x.mean(dim=(2, 3), keepdim=True)))
        assert torch.allclose(context(x), context.final(embedded), atol=1e-6)
        assert not torch.allclose(context(x), embedded, atol=1e-3)  # the final conv really runs
        out, taps = semantic(torch.rand(1, 3, 64, 96))
    assert tuple(out.shape) == (1, 128, 2, 3)  # stride 32
    assert {name: tuple(t.shape[1:]) for name, t in taps.items()} == {
        "stem": (16, 16, 24), "s3": (32, 8, 12), "s4": (64, 4, 6), "s5": (128, 2, 3)}


def test_gather_expand_stride1_keeps_the_identity_path() -> None:
    layer = GatherExpand(8, 8, 1).eval()
    nn.init.zeros_(layer.project.bn.weight)  # the expanded path then adds nothing
    x = torch.randn(1, 8, 6, 6)
    with torch.no_grad():
        assert torch.allclose(layer(x), F.relu(x))
    with pytest.raises(ValueError, match="keeps its width"):
        GatherExpand(8, 16, 1)


def test_bisenetv2_aggregation_head_and_booster_heads_in_training_only() -> None:
    model = _yolov5s("bisenetv2")
    head = model.segment
    bga = head.aggregate
    assert bga.detail_keep[0].conv.groups == 128 and bga.semantic_keep[0].conv.groups == 128  # depthwise 3x3
    assert bga.detail_down[0].conv.stride == (2, 2) and isinstance(bga.detail_down[1], nn.AvgPool2d)
    assert bga.merge.conv.out_channels == 128
    # segmentation head: 3x3 conv C_t = 1024 -> dropout 0.1 -> 1x1
    assert (head.classify.conv.conv.in_channels, head.classify.conv.conv.out_channels) == (128, 1024)
    assert head.classify.dropout.p == 0.1
    # boosters on the stem, S3, S4 and S5 before the CE block
    assert tuple(head.boosters) == BOOSTER_POSITIONS == ("stem", "s3", "s4", "s5")
    assert [b.conv.conv.in_channels for b in head.boosters.values()] == [16, 32, 64, 128]
    image = torch.rand(2, 3, 64, 96)
    assert _input_shapes(head.boosters["s5"], model.train(), image) == [(2, 128, 2, 3)]
    assert _input_shapes(head.semantic.context, model, image) == [(2, 128, 2, 3)]
    outputs = model.train()(image)
    assert sorted(outputs["aux"]) == ["booster_s3", "booster_s4", "booster_s5", "booster_stem"]
    assert all(t.shape == (2, SEG_CLASSES, 64, 96) for t in outputs["aux"].values())
    assert outputs["seg"].shape == (2, SEG_CLASSES, 64, 96)
    # eval: no booster runs (their parameters take no part) and none is returned
    used: list[str] = []
    hooks = [b.register_forward_hook(lambda m, i, o, n=name: used.append(n)) for name, b in head.boosters.items()]
    with torch.no_grad():
        evaluated = model.eval()(image)
    for hook in hooks:
        hook.remove()
    assert used == [] and set(evaluated) == {"detect", "seg"}
    assert BiSeNetV2Head(3, boosters=False).boosters is None


def test_bisenetv2_reads_the_image_not_the_trunk_and_segmentation_only_builds_no_trunk() -> None:
    model = _yolov5s("bisenetv2")
    image = torch.rand(1, 3, 64, 64)
    model.eval()
    with torch.no_grad():
        reference = model(image)["seg"]
        for parameter in list(model.backbone.parameters()) + list(model.neck.parameters()):
            parameter.add_(torch.randn_like(parameter))
        assert torch.equal(model(image)["seg"], reference)  # the trunk feeds the Detect head only
    alone = YoloV5MultiTask(SEG_CLASSES, 0, "s", "bisenetv2", 1024)
    assert alone.backbone is None and alone.neck is None and alone.detect is None
    assert count_parameters(alone) == count_parameters(alone.segment) == 3_635_148
    assert YoloV5MultiTask(SEG_CLASSES, 0, "s", "psp", 512).backbone is not None


# ---------------------------------------------------------------- recorded parameter counts
def test_head_parameter_counts_are_recorded_and_follow_the_papers_layer_tables() -> None:
    classes = SEG_CLASSES
    # PSPNet on P3 (128) with the stride-16 stage (256) for its auxiliary head
    pyramid = 4 * _conv(128, 32)
    psp_main = pyramid + _classifier(128 + 4 * 32, 512, classes)
    psp_aux = _classifier(256, 64, classes)
    # DeepLabV3+ at output stride 16: ASPP on P4 (256), low level from the stride-4 stage (64)
    aspp = _conv(256, 256) + 3 * _conv(256, 256, 3) + _conv(256, 256) + _conv(5 * 256, 256)
    deeplab = aspp + _conv(64, 48) + _conv(256 + 48, 256, 3) + _conv(256, 256, 3) + _conv(256, classes, bn=False, bias=True)
    # BiSeNetV2 from its Table 1 (expansion 6)
    detail = _conv(3, 64, 3) + _conv(64, 64, 3) + 3 * _conv(64, 64, 3) + _conv(64, 128, 3) + 2 * _conv(128, 128, 3)
    stem = _conv(3, 16, 3) + _conv(16, 8) + _conv(8, 16, 3) + _conv(32, 16, 3)

    def ge(cin: int, cout: int, stride: int) -> int:
        mid = 6 * cin
        gather = _conv(cin, cin, 3)
        if stride == 1:
            return gather + _conv(cin, mid, 3, groups=cin) + _conv(mid, cout)
        return (gather + _conv(cin, mid, 3, groups=cin) + _conv(mid, mid, 3, groups=mid) + _conv(mid, cout)
                + _conv(cin, cin, 3, groups=cin) + _conv(cin, cout))

    semantic = (stem + ge(16, 32, 2) + ge(32, 32, 1) + ge(32, 64, 2) + ge(64, 64, 1) + ge(64, 128, 2) + 3 * ge(128, 128, 1)
                + 2 * 128 + _conv(128, 128) + _conv(128, 128, 3))
    bga = 2 * (_conv(128, 128, 3, groups=128) + _conv(128, 128, bn=False)) + 3 * _conv(128, 128, 3)
    bisenet_main = detail + semantic + bga + _classifier(128, 1024, classes)
    boosters = sum(_classifier(width, 128, classes) for width in (16, 32, 64, 128))
    expected = {"psp": (psp_main, psp_aux), "deeplabv3p": (deeplab, 0), "bisenetv2": (bisenet_main, boosters)}
    # the recorded figures (docs/segmentation.md): deployed head, training-only heads
    recorded = {"psp": (1_203_468, 148_364), "deeplabv3p": (3_528_812, 0), "bisenetv2": (3_351_452, 283_696)}
    assert expected == recorded
    for name, (deployed, training_only) in recorded.items():
        head = _yolov5s(name).segment
        total = count_parameters(head)
        assert total == deployed + training_only, name
        head.remove_training_heads()
        assert count_parameters(head) == deployed, name


# ---------------------------------------------------------------- the multi-task model and its export
@pytest.mark.parametrize("head", ["psp", "deeplabv3p", "bisenetv2"])
def test_multitask_outputs_and_fused_export_view(head: str) -> None:
    torch.manual_seed(0)
    model = YoloV5MultiTask(seg_classes=4, det_classes=2, scale="n", head=head, head_channels=32)
    image = torch.rand(2, 3, 64, 96)
    outputs = model.train()(image)
    assert outputs["seg"].shape == (2, 4, 64, 96)
    assert [tuple(m.shape) for m in outputs["detect"]] == [(2, 3, 8, 12, 7), (2, 3, 4, 6, 7), (2, 3, 2, 3, 7)]
    assert ("aux" in outputs) == (head != "deeplabv3p")
    model.eval()
    with torch.no_grad():
        reference = model(image)
        exported = MultiTaskExport(fuse_model(model))(image)
        assert len(exported) == 2  # detections, segmentation: nothing of the training-only heads
        assert torch.allclose(exported[0], reference["detect"], atol=1e-4)
        assert torch.allclose(exported[1], reference["seg"], atol=1e-4)
        model.remove_training_heads()
        assert torch.equal(MultiTaskExport(model)(image)[1], exported[1])


@pytest.mark.parametrize("head", ["psp", "bisenetv2"])
def test_export_carries_no_training_only_head(tmp_path, head: str) -> None:
    torch.manual_seed(0)
    module = SegmentationModule(seg_classes=3, det_classes=2, scale="n", head=head, head_channels=32, input_size=[64, 64],
                                aux_weight=0.4 if head == "psp" else 1.0)
    network = module.export_model()
    training_only = count_parameters(module.network) - count_parameters(network)
    assert training_only > 0
    assert count_parameters(network) == count_parameters(fuse_model(module.network.__class__(3, 2, "n", head, 32, aux_head=False)))
    path = export_onnx(module, tmp_path / "m.onnx").path
    graph = onnx.load(str(path)).graph
    assert [output.name for output in graph.output] == ["detections", "seg_logits"]
    weights = sum(int(torch.tensor(list(init.dims)).prod()) for init in graph.initializer if len(init.dims) == 4)
    conv_weights = sum(m.weight.numel() for m in network.modules() if isinstance(m, nn.Conv2d))
    assert weights == conv_weights  # every convolution of the graph is a deployed one, none of a training-only head


# ---------------------------------------------------------------- losses
def test_segmentation_loss_ignores_void_and_weights_aux() -> None:
    logits = torch.randn(2, 3, 4, 4)
    aux = torch.randn(2, 3, 4, 4)
    target = torch.randint(0, 3, (2, 4, 4))
    target[:, 0] = 255
    loss, parts = SegmentationLoss(255, aux_weight=0.4)(logits, target, aux)
    main = F.cross_entropy(logits, target, ignore_index=255)
    assert torch.allclose(parts["seg"], main)
    assert torch.allclose(loss, main + 0.4 * F.cross_entropy(aux, target, ignore_index=255))


def test_segmentation_loss_adds_each_booster_with_its_weight() -> None:
    torch.manual_seed(0)
    logits = torch.randn(2, 3, 4, 4)
    boosters = {f"booster_{name}": torch.randn(2, 3, 4, 4) for name in BOOSTER_POSITIONS}
    target = torch.randint(0, 3, (2, 4, 4))
    loss, parts = SegmentationLoss(255, aux_weight=1.0)(logits, target, boosters)
    each = {name: F.cross_entropy(b, target) for name, b in boosters.items()}
    assert set(parts) == {"seg", *boosters}
    assert torch.allclose(loss, F.cross_entropy(logits, target) + sum(each.values()))
    assert torch.allclose(SegmentationLoss(255, aux_weight=0.0)(logits, target, boosters)[0], F.cross_entropy(logits, target))


def test_module_loss_reaches_the_boosters_in_training() -> None:
    torch.manual_seed(0)
    module = SegmentationModule(seg_classes=3, det_classes=0, scale="n", head="bisenetv2", head_channels=32,
                                aux_weight=1.0, input_size=[64, 64])
    batch = {"image": torch.rand(2, 3, 64, 64), "mask": torch.randint(0, 3, (2, 64, 64))}
    module.train()
    outputs = module(batch["image"])
    total, parts = module._losses(outputs, batch)
    assert set(parts) == {"seg", "booster_stem", "booster_s3", "booster_s4", "booster_s5"}
    assert torch.allclose(total, sum(parts.values()), atol=1e-5)
    total.backward()
    assert all(p.grad is not None for p in module.network.segment.boosters.parameters())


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
