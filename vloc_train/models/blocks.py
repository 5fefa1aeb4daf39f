"""Building blocks shared by every model family (YOLOv5, YOLOv8, the Siamese backbone, seg heads).

Each block does one thing. ``Conv`` folds its BatchNorm into the convolution with
:meth:`Conv.fuse` for deployment; :func:`fuse_model` applies that to a whole network.
"""

from __future__ import annotations

import math

import torch
from torch import nn

# YOLO trains with a short-memory BatchNorm; the reference parameter counts and the
# fused/unfused parity both depend on these values.
BN_EPS = 1e-3
BN_MOMENTUM = 0.03


def same_padding(kernel: int, dilation: int = 1) -> int:
    """Padding that keeps the spatial size for an odd kernel at stride 1."""
    return dilation * (kernel - 1) // 2


def make_divisible(value: float, divisor: int = 8) -> int:
    return int(math.ceil(value / divisor) * divisor)


def scale_channels(channels: int, width: float, max_channels: int = 1024) -> int:
    """Channel count of a layer at a model scale (the YOLO width multiplier)."""
    return make_divisible(min(channels, max_channels) * width, 8)


def scale_depth(repeats: int, depth: float) -> int:
    """Number of repeated blocks at a model scale (the YOLO depth multiplier)."""
    return max(round(repeats * depth), 1) if repeats > 1 else repeats


class Conv(nn.Module):
    """Conv2d (no bias) + BatchNorm + SiLU. ``fuse()`` folds the BatchNorm into the convolution."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel: int = 1,
        stride: int = 1,
        padding: int | None = None,
        groups: int = 1,
        dilation: int = 1,
        activation: bool | nn.Module = True,
    ):
        super().__init__()
        padding = same_padding(kernel, dilation) if padding is None else padding
        self.conv = nn.Conv2d(in_channels, out_channels, kernel, stride, padding, dilation=dilation, groups=groups, bias=False)
        self.bn = nn.BatchNorm2d(out_channels, eps=BN_EPS, momentum=BN_MOMENTUM)
        if activation is True:
            self.act: nn.Module = nn.SiLU(inplace=True)
        elif isinstance(activation, nn.Module):
            self.act = activation
        else:
            self.act = nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.bn is None:
            return self.act(self.conv(x))
        return self.act(self.bn(self.conv(x)))

    @torch.no_grad()
    def fuse(self) -> None:
        """Fold BatchNorm into the convolution weights (inference only)."""
        if self.bn is None:
            return
        self.conv = fuse_conv_and_bn(self.conv, self.bn)
        self.bn = None


def fuse_conv_and_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    """A new Conv2d (with bias) equal to ``bn(conv(x))`` in eval mode."""
    fused = nn.Conv2d(
        conv.in_channels,
        conv.out_channels,
        conv.kernel_size,
        conv.stride,
        conv.padding,
        dilation=conv.dilation,
        groups=conv.groups,
        bias=True,
    ).to(conv.weight.device)
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    fused.weight.copy_(conv.weight * scale.reshape(-1, 1, 1, 1))
    conv_bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
    fused.bias.copy_((conv_bias - bn.running_mean) * scale + bn.bias)
    return fused


def fuse_model(model: nn.Module) -> nn.Module:
    """Fuse every block that knows how (``Conv.fuse``), in place; returns the model in eval mode."""
    model.eval()
    for module in model.modules():
        if module is not model and hasattr(module, "fuse") and callable(module.fuse):
            module.fuse()
    return model


class DWConv(Conv):
    """Depthwise convolution (groups = gcd of the channel counts)."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int = 1, stride: int = 1, activation: bool = True):
        super().__init__(in_channels, out_channels, kernel, stride, groups=math.gcd(in_channels, out_channels), activation=activation)


class GhostConv(nn.Module):
    """Ghost convolution (Han et al. 2020): half the channels from a Conv, half from a cheap depthwise 5x5 on them."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int = 1, stride: int = 1, activation: bool = True):
        super().__init__()
        hidden = out_channels // 2
        self.primary = Conv(in_channels, hidden, kernel, stride, activation=activation)
        self.cheap = Conv(hidden, hidden, 5, 1, groups=hidden, activation=activation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        primary = self.primary(x)
        return torch.cat((primary, self.cheap(primary)), dim=1)


class Bottleneck(nn.Module):
    """Two convolutions with an optional residual connection."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        shortcut: bool = True,
        groups: int = 1,
        kernels: tuple[int, int] = (3, 3),
        expansion: float = 0.5,
    ):
        super().__init__()
        hidden = int(out_channels * expansion)
        self.reduce = Conv(in_channels, hidden, kernels[0], 1)
        self.expand = Conv(hidden, out_channels, kernels[1], 1, groups=groups)
        self.residual = shortcut and in_channels == out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.expand(self.reduce(x))
        return x + y if self.residual else y


class C3(nn.Module):
    """CSP bottleneck with three convolutions (YOLOv5)."""

    def __init__(self, in_channels: int, out_channels: int, repeats: int = 1, shortcut: bool = True, groups: int = 1, expansion: float = 0.5):
        super().__init__()
        hidden = int(out_channels * expansion)
        self.main = Conv(in_channels, hidden, 1, 1)
        self.bypass = Conv(in_channels, hidden, 1, 1)
        self.merge = Conv(2 * hidden, out_channels, 1)
        self.blocks = nn.Sequential(
            *(Bottleneck(hidden, hidden, shortcut, groups, kernels=(1, 3), expansion=1.0) for _ in range(repeats))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.merge(torch.cat((self.blocks(self.main(x)), self.bypass(x)), dim=1))


class C2f(nn.Module):
    """CSP bottleneck with two convolutions, every block's output kept (YOLOv8)."""

    def __init__(self, in_channels: int, out_channels: int, repeats: int = 1, shortcut: bool = False, groups: int = 1, expansion: float = 0.5):
        super().__init__()
        self.hidden = int(out_channels * expansion)
        self.split = Conv(in_channels, 2 * self.hidden, 1, 1)
        self.merge = Conv((2 + repeats) * self.hidden, out_channels, 1)
        self.blocks = nn.ModuleList(
            Bottleneck(self.hidden, self.hidden, shortcut, groups, kernels=(3, 3), expansion=1.0) for _ in range(repeats)
        )
        self.split_halves: nn.ModuleList | None = None  # the deployment form of ``split``, built by fuse()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.split_halves is not None:
            outputs = [half(x) for half in self.split_halves]
        else:
            outputs = list(self.split(x).chunk(2, dim=1))
        for block in self.blocks:
            outputs.append(block(outputs[-1]))
        return self.merge(torch.cat(outputs, dim=1))

    @torch.no_grad()
    def fuse(self) -> None:
        """Fold the BatchNorms and cut the 1x1 ``split`` convolution into two of ``hidden`` channels each.

        The same function and the same weights (so the same parameter count), but the two halves
        need no channel slicing: onnxruntime runs a slice outside its blocked NCHWc layout, which
        costs a reorder out, two slices and reorders back in every C2f, and keeps the bottlenecks'
        residual additions out of the convolutions (scripts/bench_lightv8n.py; docs/detection.md).
        """
        if self.split_halves is not None:
            return
        self.split.fuse()
        fused = self.split.conv
        halves = []
        for part in (slice(0, self.hidden), slice(self.hidden, 2 * self.hidden)):
            half = Conv(fused.in_channels, self.hidden, 1, 1, activation=self.split.act)
            half.conv = nn.Conv2d(fused.in_channels, self.hidden, 1, bias=True).to(fused.weight.device)
            half.conv.weight.copy_(fused.weight[part])
            half.conv.bias.copy_(fused.bias[part])
            half.bn = None
            halves.append(half)
        self.split_halves = nn.ModuleList(halves)
        self.split = None


class SPPF(nn.Module):
    """Spatial pyramid pooling, fast: three chained max-pools equal pools of 5, 9 and 13."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int = 5):
        super().__init__()
        hidden = in_channels // 2
        self.reduce = Conv(in_channels, hidden, 1, 1)
        self.merge = Conv(hidden * 4, out_channels, 1, 1)
        self.pool = nn.MaxPool2d(kernel_size=kernel, stride=1, padding=kernel // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = [self.reduce(x)]
        for _ in range(3):
            pooled.append(self.pool(pooled[-1]))
        return self.merge(torch.cat(pooled, dim=1))


class Concat(nn.Module):
    """Concatenate a list of tensors along ``dim``."""

    def __init__(self, dim: int = 1):
        super().__init__()
        self.dim = dim

    def forward(self, tensors: list[torch.Tensor]) -> torch.Tensor:
        return torch.cat(tensors, dim=self.dim)


class Upsample(nn.Upsample):
    """Nearest-neighbour 2x upsampling, as in the YOLO necks."""

    def __init__(self, scale_factor: float = 2.0, mode: str = "nearest"):
        super().__init__(scale_factor=scale_factor, mode=mode)


def count_parameters(model: nn.Module) -> int:
    return sum(parameter.numel() for parameter in model.parameters())
