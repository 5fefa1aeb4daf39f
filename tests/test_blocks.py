"""Shared building blocks: reference parameter counts and exact BatchNorm fusion."""

from __future__ import annotations

import copy

import torch

from vloc_train.models.blocks import C3, SPPF, C2f, Conv, GhostConv, count_parameters, fuse_model
from vloc_train.models.yolov5 import CSPDarknet


def test_ghostconv_parameter_counts_match_reference():
    assert count_parameters(GhostConv(128, 256, 3, 2)) == 151_168
    assert count_parameters(Conv(128, 256, 3, 2)) == 295_424
    assert count_parameters(GhostConv(64, 64, 3, 2)) == 19_360
    assert count_parameters(Conv(64, 64, 3, 2)) == 36_992


def test_yolov5s_backbone_matches_reference():
    backbone = CSPDarknet("s")
    assert count_parameters(backbone) == 4_171_456
    stages = backbone.forward_stages(torch.zeros(1, 3, 224, 224))
    assert [tuple(s.shape[1:]) for s in stages] == [(64, 56, 56), (128, 28, 28), (256, 14, 14), (512, 7, 7)]


def test_fusion_preserves_outputs():
    torch.manual_seed(0)
    model = torch.nn.Sequential(Conv(3, 16, 3, 2), C3(16, 16, 2), C2f(16, 32, 1, True), SPPF(32, 32), GhostConv(32, 32, 3, 1))
    model.train()
    for _ in range(3):  # give BatchNorm non-trivial running statistics
        model(torch.randn(4, 3, 32, 32))
    model.eval()
    x = torch.randn(2, 3, 32, 32)
    expected = model(x)
    fused = fuse_model(copy.deepcopy(model))
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    torch.testing.assert_close(fused(x), expected, atol=1e-5, rtol=1e-4)
