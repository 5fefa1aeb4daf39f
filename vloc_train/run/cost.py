"""Cost figures of a network: parameters, fp32 size and GFLOPs (FLOPs / 1e9 = 2 x MACs)."""

from __future__ import annotations

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode


def parameter_count(model: nn.Module) -> int:
    return sum(parameter.numel() for parameter in model.parameters())


def fp32_size_mb(model: nn.Module) -> float:
    """Size of the weights and buffers stored as float32, in MB (1e6 bytes, as the papers report)."""
    elements = sum(t.numel() for t in model.parameters()) + sum(b.numel() for b in model.buffers() if b.dtype.is_floating_point)
    return elements * 4 / 1e6


@torch.no_grad()
def gflops(model: nn.Module, example_input: torch.Tensor) -> float:
    """FLOPs of one forward pass on ``example_input`` / 1e9.

    FlopCounterMode counts a multiply-add as 2 FLOPs, so YOLOv8n (fused) at 640 x 640
    gives about 8.7, the figure the ultralytics tables call "GFLOPs".
    """
    was_training = model.training
    model.eval()
    counter = FlopCounterMode(display=False)
    with counter:
        model(example_input)
    model.train(was_training)
    return counter.get_total_flops() / 1e9
