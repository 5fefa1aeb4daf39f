"""The Siamese loop-closure network of seed 000: one weight-shared branch, image -> embedding.

A branch is a backbone (this project's YOLOv5s CSPDarknet, or a torchvision baseline built
with ``weights=None``) followed by the paper's head: AdaptiveAvgPool(1) -> Flatten ->
Linear(C, 1000) -> Sigmoid. Two images are compared by the distance between their
embeddings; "same place" means a small distance.
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import torch
import torchvision
from torch import nn
from torch.fx.experimental.optimization import fuse as fx_fuse_conv_bn

from vloc_train.models.blocks import fuse_model
from vloc_train.models.yolov5 import CSPDarknet

DISTANCES = ("euclidean", "l2_euclidean", "cosine")


def _yolov5_backbone(yolo_scale: str = "s") -> tuple[nn.Module, int]:
    backbone = CSPDarknet(yolo_scale)
    return backbone, backbone.out_channels


def _resnet_backbone(builder: Callable[..., torchvision.models.ResNet]) -> tuple[nn.Module, int]:
    resnet = builder(weights=None)
    channels = resnet.fc.in_features
    # Everything up to (not including) the classifier's pooling: the stride-32 feature map.
    features = nn.Sequential(resnet.conv1, resnet.bn1, resnet.relu, resnet.maxpool, resnet.layer1, resnet.layer2, resnet.layer3, resnet.layer4)
    return features, channels


def _alexnet_backbone() -> tuple[nn.Module, int]:
    alexnet = torchvision.models.alexnet(weights=None)
    return alexnet.features, 256


def _googlenet_backbone() -> tuple[nn.Module, int]:
    googlenet = torchvision.models.googlenet(weights=None, aux_logits=False, init_weights=True)
    names = [
        "conv1", "maxpool1", "conv2", "conv3", "maxpool2", "inception3a", "inception3b", "maxpool3",
        "inception4a", "inception4b", "inception4c", "inception4d", "inception4e", "maxpool4", "inception5a", "inception5b",
    ]  # fmt: skip
    return nn.Sequential(*(getattr(googlenet, name) for name in names)), 1024


# Name -> constructor returning (feature extractor, channels of its output map).
BACKBONES: dict[str, Callable[..., tuple[nn.Module, int]]] = {
    "yolov5": _yolov5_backbone,
    "resnet18": lambda: _resnet_backbone(torchvision.models.resnet18),
    "resnet50": lambda: _resnet_backbone(torchvision.models.resnet50),
    "alexnet": _alexnet_backbone,
    "googlenet": _googlenet_backbone,
}


def build_backbone(name: str, yolo_scale: str = "s") -> tuple[nn.Module, int]:
    if name not in BACKBONES:
        raise ValueError(f"unknown Siamese backbone {name!r}; choose from {', '.join(BACKBONES)}")
    return BACKBONES[name](yolo_scale) if name == "yolov5" else BACKBONES[name]()


class EmbeddingHead(nn.Module):
    """The paper's head: AdaptiveAvgPool(1) -> Flatten -> Linear(C, D) -> Sigmoid."""

    def __init__(self, in_channels: int, embedding_dim: int = 1000):
        super().__init__()
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.flatten = nn.Flatten()
        self.linear = nn.Linear(in_channels, embedding_dim)
        self.sigmoid = nn.Sigmoid()

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.sigmoid(self.linear(self.flatten(self.pool(features))))


INPUT_NORMS = ("fixed", "per_image")


class InputNormalize(nn.Module):
    """Input normalisation inside the network, so the ONNX file carries it.

    ``fixed``: (x - mean) / std with given per-channel values. ``per_image``: each image's
    channels standardised by their own mean and std, which removes global illumination and
    colour casts (time of day, season) before the first convolution.
    """

    def __init__(self, mean: list[float], std: list[float], mode: str = "fixed"):
        super().__init__()
        if mode not in INPUT_NORMS:
            raise ValueError(f"unknown input normalisation {mode!r}; choose from {', '.join(INPUT_NORMS)}")
        if len(mean) != 3 or len(std) != 3 or any(value <= 0 for value in std):
            raise ValueError(f"normalisation needs 3 means and 3 positive stds, got mean={mean} std={std}")
        self.mode = mode
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.mode == "per_image":
            mean = x.mean(dim=(2, 3), keepdim=True)
            std = torch.sqrt(((x - mean) ** 2).mean(dim=(2, 3), keepdim=True) + 1e-6)
            return (x - mean) / std
        return (x - self.mean) / self.std


class EmbeddingBranch(nn.Module):
    """One branch of the Siamese network: RGB image in [0, 1], (N, 3, H, W) -> embedding (N, D)."""

    def __init__(
        self,
        backbone: str = "yolov5",
        embedding_dim: int = 1000,
        mean: list[float] | None = None,
        std: list[float] | None = None,
        yolo_scale: str = "s",
        input_norm: str = "fixed",
    ):
        super().__init__()
        self.backbone_name = backbone
        self.normalize = InputNormalize(mean or [0.0, 0.0, 0.0], std or [1.0, 1.0, 1.0], input_norm)
        self.backbone, self.feature_channels = build_backbone(backbone, yolo_scale)
        self.head = EmbeddingHead(self.feature_channels, embedding_dim)
        self.embedding_dim = embedding_dim

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.head(self.backbone(self.normalize(images)))


def pair_distance(embedding_a: torch.Tensor, embedding_b: torch.Tensor, distance: str = "euclidean") -> torch.Tensor:
    """Distance per row: Euclidean (the paper), Euclidean of L2-normalised vectors, or 1 - cosine."""
    if distance == "euclidean":
        # A small epsilon keeps the gradient of the square root finite for identical embeddings.
        return torch.sqrt(((embedding_a - embedding_b) ** 2).sum(dim=1) + 1e-12)
    if distance == "l2_euclidean":
        a = nn.functional.normalize(embedding_a, dim=1)
        b = nn.functional.normalize(embedding_b, dim=1)
        return torch.sqrt(((a - b) ** 2).sum(dim=1) + 1e-12)
    if distance == "cosine":
        return 1.0 - nn.functional.cosine_similarity(embedding_a, embedding_b, dim=1)
    raise ValueError(f"unknown distance {distance!r}; choose from {', '.join(DISTANCES)}")


class SiameseNetwork(nn.Module):
    """Two weight-shared branches (one module applied twice) and the pair distance."""

    def __init__(
        self,
        backbone: str = "yolov5",
        embedding_dim: int = 1000,
        distance: str = "euclidean",
        mean: list[float] | None = None,
        std: list[float] | None = None,
        yolo_scale: str = "s",
        input_norm: str = "fixed",
    ):
        super().__init__()
        if distance not in DISTANCES:
            raise ValueError(f"unknown distance {distance!r}; choose from {', '.join(DISTANCES)}")
        self.branch = EmbeddingBranch(backbone, embedding_dim, mean, std, yolo_scale, input_norm)
        self.distance = distance

    def embed(self, images: torch.Tensor) -> torch.Tensor:
        return self.branch(images)

    def forward(self, images_a: torch.Tensor, images_b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns (embedding_a, embedding_b, distance). Both images go through one batched pass."""
        embeddings = self.branch(torch.cat([images_a, images_b], dim=0))
        embedding_a, embedding_b = embeddings.split(images_a.shape[0], dim=0)
        return embedding_a, embedding_b, pair_distance(embedding_a, embedding_b, self.distance)


def fused_branch(branch: EmbeddingBranch) -> nn.Module:
    """A deployable copy of a branch: eval mode, every BatchNorm folded into its convolution."""
    deployed = copy.deepcopy(branch).cpu().eval()
    if deployed.backbone_name == "yolov5":
        return fuse_model(deployed)
    # torchvision backbones keep BatchNorm as separate modules; torch.fx folds each Conv2d+BN pair.
    return fx_fuse_conv_bn(deployed).eval()
