"""YOLOv8 structure against REFERENCE.md: total and per-layer parameters, shapes, GhostConv, fusion."""

from __future__ import annotations

import pytest
import torch

from vloc_train.models.blocks import Conv, GhostConv, count_parameters, fuse_model
from vloc_train.models.yolov8 import DecodedDetector, YOLOv8, build_yolov8, dfl_expectation, make_anchors


def test_yolov8n_total_params_match_reference():
    model = build_yolov8(num_classes=80, scale="n")
    assert count_parameters(model) == 3_157_200
    assert count_parameters(fuse_model(model)) == 3_151_904


@pytest.mark.parametrize(
    "layer, params",
    [("layer7", 295_424), ("layer8", 460_288), ("layer9", 164_608), ("layer12", 148_224), ("layer15", 37_248),
     ("layer18", 123_648), ("layer19", 147_712), ("layer21", 493_056), ("head", 897_664)],
)
def test_yolov8n_per_layer_params(layer, params):
    assert count_parameters(getattr(build_yolov8(80, "n"), layer)) == params


def test_yolov8s_params_match_reference():
    # ultralytics reports 11,166,560 parameters for yolov8s.yaml at nc = 80
    assert count_parameters(build_yolov8(80, "s")) == 11_166_560


def test_output_shapes_at_640():
    model = build_yolov8(80, "n").eval()
    with torch.no_grad():
        features = model.forward_features(torch.zeros(1, 3, 640, 640))
        decoded = model.predict(torch.zeros(1, 3, 640, 640))
    assert features["layer15"].shape == (1, 64, 80, 80)
    assert features["layer18"].shape == (1, 128, 40, 40)
    assert features["layer21"].shape == (1, 256, 20, 20)
    assert decoded.shape == (1, 84, 8400)
    assert model.strides == (8, 16, 32)


def test_ghostconv_params_match_reference():
    assert count_parameters(GhostConv(128, 256, 3, 2)) == 151_168
    assert count_parameters(Conv(128, 256, 3, 2)) == 295_424
    assert count_parameters(GhostConv(64, 64, 3, 2)) == 19_360
    assert count_parameters(Conv(64, 64, 3, 2)) == 36_992


def test_gdetect_replaces_every_3x3_conv_of_the_head():
    head = build_yolov8(13, head="gdetect").head
    branches = list(head.box_branches) + list(head.class_branches)
    assert len(branches) == 6  # 3 levels x (box, class)
    for branch in branches:
        assert isinstance(branch[0], GhostConv) and isinstance(branch[1], GhostConv)
        assert isinstance(branch[2], torch.nn.Conv2d) and branch[2].kernel_size == (1, 1)
    assert count_parameters(head) < count_parameters(build_yolov8(13).head)


def test_trim_structure_drops_p5_and_has_two_heads():
    model = build_yolov8(13, structure="trim").eval()
    for removed in ("layer7", "layer8", "layer19", "layer21"):
        assert not hasattr(model, removed)
    assert model.strides == (8, 16)
    with torch.no_grad():
        raw = model(torch.zeros(1, 3, 320, 320))
    assert [tuple(x.shape) for x in raw] == [(1, 64 + 13, 40, 40), (1, 64 + 13, 20, 20)]
    assert not hasattr(model, "layer16") and not hasattr(model, "layer18")  # heads on layers 15 and 12
    other_reading = build_yolov8(13, structure="trim", trim_heads="15_18")
    assert hasattr(other_reading, "layer18") and count_parameters(other_reading) - count_parameters(model) == 36_992 + 123_648
    full = count_parameters(build_yolov8(13))
    light = count_parameters(build_yolov8(13, head="gdetect", structure="trim"))
    # Our construction: -73% params (paper: -72%); see docs/detection.md.
    assert light / full == pytest.approx(0.27, abs=0.01)


def test_gdetect_single_has_one_ghostconv_per_branch_and_costs_under_0_59_of_yolov8n():
    from vloc_train.models.blocks import fuse_model
    from vloc_train.run.cost import gflops

    single = build_yolov8(13, head="gdetect_single", structure="trim")
    for branch in list(single.head.box_branches) + list(single.head.class_branches):
        assert isinstance(branch[0], GhostConv) and isinstance(branch[1], torch.nn.Conv2d) and len(branch) == 2
    paper = build_yolov8(13, head="gdetect", structure="trim")
    # One GhostConv fewer per branch: its parameters and nothing else.
    dropped = sum(count_parameters(branch[1]) for branch in list(paper.head.box_branches) + list(paper.head.class_branches))
    assert count_parameters(paper) - count_parameters(single) == dropped
    image = torch.zeros(1, 3, 640, 640)
    full_flops = gflops(_Predict(fuse_model(build_yolov8(13).eval())), image)
    single_flops = gflops(_Predict(fuse_model(single.eval())), image)
    paper_flops = gflops(_Predict(fuse_model(paper.eval())), image)
    assert single_flops / full_flops <= 0.59 < paper_flops / full_flops  # docs/detection.md: 0.545 and 0.621
    with torch.no_grad():
        assert [tuple(x.shape) for x in single.eval()(torch.zeros(1, 3, 320, 320))] == [(1, 77, 40, 40), (1, 77, 20, 20)]


class _Predict(torch.nn.Module):
    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, x):
        return self.model.predict(x)


@pytest.mark.parametrize("head, structure", [("detect", "full"), ("gdetect", "trim"), ("gdetect_single", "trim")])
def test_fused_equals_unfused(head, structure):
    torch.manual_seed(0)
    model = build_yolov8(13, head=head, structure=structure)
    model.train()
    with torch.no_grad():  # give BatchNorm non-trivial statistics
        for _ in range(3):
            model(torch.rand(2, 3, 128, 128))
    model.eval()
    image = torch.rand(2, 3, 128, 128)
    with torch.no_grad():
        reference = model.predict(image)
        fused = fuse_model(model).predict(image)
    assert torch.allclose(reference, fused, atol=1e-4, rtol=1e-4)


def test_dfl_module_equals_softmax_expectation():
    model = build_yolov8(1)
    logits = torch.randn(2, 64, 7)
    expected = dfl_expectation(logits.transpose(1, 2), 16).transpose(1, 2)
    assert torch.allclose(model.head.dfl(logits), expected, atol=1e-5)


def test_bad_arguments_are_refused_with_choices():
    with pytest.raises(ValueError, match="choose from"):
        YOLOv8(80, head="fancy")
    with pytest.raises(ValueError, match="choose from"):
        YOLOv8(80, structure="tiny")
    with pytest.raises(ValueError, match="scale"):
        YOLOv8(80, scale="x")


def _reference_decode(raw: list[torch.Tensor], strides: tuple[int, ...], num_classes: int, reg_max: int = 16) -> torch.Tensor:
    """The decoding written from its definition (softmax expectation over the bins, ltrb -> cx cy w h)."""
    batch = raw[0].shape[0]
    flat = torch.cat([x.reshape(batch, 4 * reg_max + num_classes, -1) for x in raw], 2).transpose(1, 2)
    distances = dfl_expectation(flat[..., : 4 * reg_max], reg_max)  # (N, A, 4)
    points, point_strides = make_anchors([tuple(x.shape[2:]) for x in raw], list(strides), flat.device, flat.dtype)
    x1y1 = (points - distances[..., :2]) * point_strides
    x2y2 = (points + distances[..., 2:]) * point_strides
    boxes = torch.cat(((x1y1 + x2y2) / 2, x2y2 - x1y1), -1)
    return torch.cat((boxes, flat[..., 4 * reg_max :].sigmoid()), -1).transpose(1, 2)


@pytest.mark.parametrize("head, structure", [("detect", "full"), ("gdetect", "trim")])
def test_predict_and_decode_equal_the_reference_decoding(head, structure):
    torch.manual_seed(0)
    model = build_yolov8(13, head=head, structure=structure).eval()
    image = torch.rand(2, 3, 96, 128)
    with torch.no_grad():
        raw = model(image)
        reference = _reference_decode(raw, model.strides, 13)
        predicted = model.predict(image)
        decoded = model.head.decode(raw)
    assert predicted.shape == (2, 4 + 13, sum(x.shape[2] * x.shape[3] for x in raw))
    torch.testing.assert_close(predicted, reference, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(decoded, reference, atol=1e-4, rtol=1e-5)


def test_dfl_is_stable_for_large_logits():
    logits = torch.full((1, 64, 3), 1e4)
    logits[:, 5] = 2e4  # bin 5 of the left distance dominates
    distances = build_yolov8(1).head.dfl(logits)
    assert torch.isfinite(distances).all()
    torch.testing.assert_close(distances[0, :, 0], torch.tensor([5.0, 7.5, 7.5, 7.5]))


def test_export_graph_has_no_softmax_slices_or_anchor_arithmetic():
    """The deployment graph: no Softmax (slow over a non-last axis in onnxruntime), no channel slices
    in the C2f layers, no shape arithmetic for the anchors (constants of the fixed input size)."""
    import io
    import warnings

    import onnx

    model = DecodedDetector(fuse_model(build_yolov8(13, head="gdetect", structure="trim"))).eval()
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, (torch.rand(1, 3, 64, 64),), buffer, opset_version=17, dynamo=False,
                          input_names=["images"], dynamic_axes={"images": {0: "batch"}})  # fmt: skip
    graph = onnx.load_from_string(buffer.getvalue()).graph
    ops = {node.op_type for node in graph.node}
    assert "Conv" in ops and "Exp" in ops
    assert not ops & {"Softmax", "Range", "ConstantOfShape"}
    constants = {init.name for init in graph.initializer} | {o for n in graph.node if n.op_type == "Constant" for o in n.output}
    # C2f's split convolution is two convolutions once fused: no channel slicing in the layers
    assert not [node.name for node in graph.node if node.op_type in ("Slice", "Split") and "/layer" in node.name]
    # torch.meshgrid of the anchors, when the exporter has not folded it: constant inputs only
    assert all(set(node.input) <= constants for node in graph.node if node.op_type == "Expand")
