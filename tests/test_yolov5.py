"""YOLOv5 v6.0 detector: parameter counts against ultralytics' published summaries, shapes, fusion."""

from __future__ import annotations

import pytest
import torch

from vloc_train.models.blocks import count_parameters, fuse_model
from vloc_train.models.yolov5 import YoloV5, YoloV5Detect


# ultralytics v6.0 prints the unfused count when it builds a model and the fused count
# after fuse(): yolov5s 7,235,389 / 7,225,885, yolov5n 1,872,157 / 1,867,405 (nc = 80).
@pytest.mark.parametrize(
    "scale, unfused, fused",
    [("s", 7_235_389, 7_225_885), ("n", 1_872_157, 1_867_405)],
)
def test_parameter_counts_match_reference(scale: str, unfused: int, fused: int) -> None:
    model = YoloV5(num_classes=80, scale=scale)
    assert count_parameters(model) == unfused
    assert round(count_parameters(model) / 1e6, 2) == {"s": 7.24, "n": 1.87}[scale]
    assert count_parameters(fuse_model(model)) == fused


def test_backbone_matches_reference_count() -> None:
    assert count_parameters(YoloV5(80, "s").backbone) == 4_171_456


def test_training_maps_and_decoded_eval_output_shapes() -> None:
    model = YoloV5(num_classes=3, scale="n")
    image = torch.rand(2, 3, 64, 96)
    maps = model(image)
    assert [tuple(m.shape) for m in maps] == [(2, 3, 8, 12, 8), (2, 3, 4, 6, 8), (2, 3, 2, 3, 8)]
    model.eval()
    decoded = model(image)
    assert decoded.shape == (2, 3 * (8 * 12 + 4 * 6 + 2 * 3), 8)
    assert torch.all((decoded[..., 4:] >= 0) & (decoded[..., 4:] <= 1))


def test_decode_places_a_zero_logit_box_at_cell_centre_with_anchor_size() -> None:
    head = YoloV5Detect(1, (4,), anchors=((10, 20, 30, 40, 50, 60),), strides=(8,))
    raw = torch.zeros(1, 3, 2, 2, 6)  # sigmoid(0) = 0.5: xy offset 0.5, wh = anchor
    decoded = head.decode([raw]).view(1, 3, 2, 2, 6)
    assert torch.allclose(decoded[0, 1, 1, 0, :4], torch.tensor([0.5 * 8, 1.5 * 8, 30.0, 40.0]))


def test_fused_model_matches_unfused_in_eval() -> None:
    torch.manual_seed(0)
    model = YoloV5(num_classes=5, scale="n")
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
    model.eval()
    image = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        reference = model(image)
        fused = fuse_model(model)(image)
    assert torch.allclose(reference, fused, atol=1e-4)


def test_unknown_scale_is_rejected_with_choices() -> None:
    with pytest.raises(ValueError, match="unknown YOLOv5 scale 'x'"):
        YoloV5(80, "x")
