"""The Siamese loop-closure network of seed 000: one weight-shared branch, image -> embedding.

A branch is a backbone (this project's YOLOv5s CSPDarknet, or a torchvision baseline built
with ``weights=None``) followed by the paper's head: AdaptiveAvgPool(1) -> Flatten ->
Linear(C, 1000) -> Sigmoid. Two images are compared by the distance between their
embeddings; "same place" means a small distance.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from typing import Any

import torch
import torchvision
from torch import nn
from torch.fx.experimental.optimization import fuse as fx_fuse_conv_bn

from vloc_train.models.blocks import fuse_model
from vloc_train.models.network_spec import build_from_spec, plain_spec, target_of
from vloc_train.models.yolov5 import CSPDarknet

DISTANCES = ("euclidean", "l2_euclidean", "cosine")


# ------------------------------------------------------------------ backbone constructors
# A backbone is named in its model config by a Hydra spec, ``backbone: {_target_: <constructor>}``;
# the constructor returns (feature extractor, channels of its output map) and may take
# ``yolo_scale``. A new backbone is a constructor and a config file, nothing here changes.
def yolov5_backbone(yolo_scale: str = "s") -> tuple[nn.Module, int]:
    """This project's YOLOv5 CSPDarknet (v6.0 layout; scale s: 512 x 7 x 7 at 224)."""
    backbone = CSPDarknet(yolo_scale)
    return backbone, backbone.out_channels


def _resnet_features(builder: Callable[..., torchvision.models.ResNet]) -> tuple[nn.Module, int]:
    resnet = builder(weights=None)
    channels = resnet.fc.in_features
    # Everything up to (not including) the classifier's pooling: the stride-32 feature map.
    features = nn.Sequential(resnet.conv1, resnet.bn1, resnet.relu, resnet.maxpool, resnet.layer1, resnet.layer2, resnet.layer3, resnet.layer4)
    return features, channels


def resnet18_backbone() -> tuple[nn.Module, int]:
    """torchvision ResNet-18 without its classifier, from scratch."""
    return _resnet_features(torchvision.models.resnet18)


def resnet50_backbone() -> tuple[nn.Module, int]:
    """torchvision ResNet-50 without its classifier, from scratch (seed 000's 98 MB baseline)."""
    return _resnet_features(torchvision.models.resnet50)


def alexnet_backbone() -> tuple[nn.Module, int]:
    """torchvision AlexNet's convolutional features, from scratch."""
    alexnet = torchvision.models.alexnet(weights=None)
    return alexnet.features, 256


def googlenet_backbone() -> tuple[nn.Module, int]:
    """torchvision GoogLeNet up to inception5b, without auxiliary heads, from scratch."""
    googlenet = torchvision.models.googlenet(weights=None, aux_logits=False, init_weights=True)
    names = [
        "conv1", "maxpool1", "conv2", "conv3", "maxpool2", "inception3a", "inception3b", "maxpool3",
        "inception4a", "inception4b", "inception4c", "inception4d", "inception4e", "maxpool4", "inception5a", "inception5b",
    ]  # fmt: skip
    return nn.Sequential(*(getattr(googlenet, name) for name in names)), 1024


# The names that stand for a constructor above (``<name>_backbone``): ``backbone="resnet50"`` from
# Python callers, command-line overrides and checkpoints from before backbone specs. A new
# backbone needs no entry: its config names its constructor.
BUILT_IN_BACKBONES = ("yolov5", "resnet18", "resnet50", "alexnet", "googlenet")


def backbone_spec(backbone: str | Mapping[str, Any]) -> dict[str, Any]:
    """A backbone's spec: a built-in name as ``{_target_: ...<name>_backbone}``, a mapping as it is."""
    if isinstance(backbone, str):
        if backbone not in BUILT_IN_BACKBONES:
            raise ValueError(
                f"unknown Siamese backbone {backbone!r}; choose from {', '.join(BUILT_IN_BACKBONES)} "
                "(another backbone: model.backbone._target_ = its constructor)"
            )
        return {"_target_": target_of(globals()[f"{backbone}_backbone"])}
    return plain_spec(backbone, "model.backbone")


def backbone_label(backbone: str | Mapping[str, Any]) -> str:
    """A short name: the built-in name, else the constructor's ``_target_``."""
    spec = backbone_spec(backbone)
    built_in = {target_of(globals()[f"{name}_backbone"]): name for name in BUILT_IN_BACKBONES}
    return built_in.get(spec["_target_"], spec["_target_"])


def build_backbone(backbone: str | Mapping[str, Any], yolo_scale: str = "s") -> tuple[nn.Module, int]:
    """(feature extractor, output channels) of a built-in name or a ``{_target_: ...}`` spec.

    ``yolo_scale`` goes to constructors that take it (the YOLOv5 one) and is ignored by the others.
    """
    built, _ = build_from_spec(backbone_spec(backbone), "model.backbone", {"yolo_scale": yolo_scale})
    ok = isinstance(built, tuple) and len(built) == 2 and isinstance(built[0], nn.Module) and isinstance(built[1], int)
    if not ok:
        raise ValueError(f"backbone {backbone_label(backbone)!r}: the constructor must return (nn.Module, output channels)")
    return built


POOLINGS = ("avg", "gem")
ACTIVATIONS = ("sigmoid", "none")


class GeneralizedMeanPool(nn.Module):
    """GeM pooling (Radenović et al. 2018): (mean of x^p over each cell)^(1/p), p learnt from 3.

    p = 1 is average pooling and p -> inf max pooling; learning p lets the head weigh the few
    strong, distinctive activations of a place above the many weak ones an average dilutes.
    """

    def __init__(self, grid: tuple[int, int], p: float = 3.0, eps: float = 1e-6):
        super().__init__()
        self.grid = grid
        self.p = nn.Parameter(torch.tensor(float(p)))
        self.eps = eps

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        pooled = nn.functional.adaptive_avg_pool2d(features.clamp(min=self.eps).pow(self.p), self.grid)
        return pooled.pow(1.0 / self.p)


class EmbeddingHead(nn.Module):
    """The paper's head: AdaptiveAvgPool(1) -> Flatten -> Linear(C, D) -> Sigmoid.

    ``pool_grid`` (rows, columns) averages the feature map over a grid of cells instead of one and
    keeps the cells apart in the linear layer, so the embedding knows *where* in the frame a
    feature is (the horizon, the track, a tree line) and not only that it occurs; (1, 1) is the paper's.
    ``pooling="gem"`` replaces the average by :class:`GeneralizedMeanPool`. ``activation="none"``
    drops the sigmoid: a sigmoid embedding lives in the positive orthant, so after L2
    normalisation no two places can be more than 90 degrees apart, which wastes most of the
    sphere a metric-learning loss could spread them over.
    """

    def __init__(self, in_channels: int, embedding_dim: int = 1000, pool_grid: tuple[int, int] = (1, 1),
                 pooling: str = "avg", activation: str = "sigmoid"):
        super().__init__()
        rows, columns = (int(v) for v in pool_grid)
        if rows < 1 or columns < 1:
            raise ValueError(f"pool_grid must be two positive ints (rows, columns), got {list(pool_grid)}")
        if pooling not in POOLINGS:
            raise ValueError(f"unknown pooling {pooling!r}; choose from {', '.join(POOLINGS)}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown embedding activation {activation!r}; choose from {', '.join(ACTIVATIONS)}")
        self.pool = nn.AdaptiveAvgPool2d((rows, columns)) if pooling == "avg" else GeneralizedMeanPool((rows, columns))
        self.flatten = nn.Flatten()
        self.linear = nn.Linear(in_channels * rows * columns, embedding_dim)
        self.activation = nn.Sigmoid() if activation == "sigmoid" else nn.Identity()

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.activation(self.linear(self.flatten(self.pool(features))))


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
        backbone: str | Mapping[str, Any] = "yolov5",
        embedding_dim: int = 1000,
        mean: list[float] | None = None,
        std: list[float] | None = None,
        yolo_scale: str = "s",
        input_norm: str = "fixed",
        pool_grid: tuple[int, int] = (1, 1),
        pooling: str = "avg",
        activation: str = "sigmoid",
    ):
        super().__init__()
        self.backbone_name = backbone_label(backbone)
        self.normalize = InputNormalize(mean or [0.0, 0.0, 0.0], std or [1.0, 1.0, 1.0], input_norm)
        self.backbone, self.feature_channels = build_backbone(backbone, yolo_scale)
        self.head = EmbeddingHead(self.feature_channels, embedding_dim, pool_grid, pooling, activation)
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
        backbone: str | Mapping[str, Any] = "yolov5",
        embedding_dim: int = 1000,
        distance: str = "euclidean",
        mean: list[float] | None = None,
        std: list[float] | None = None,
        yolo_scale: str = "s",
        input_norm: str = "fixed",
        pool_grid: tuple[int, int] = (1, 1),
        pooling: str = "avg",
        activation: str = "sigmoid",
    ):
        super().__init__()
        if distance not in DISTANCES:
            raise ValueError(f"unknown distance {distance!r}; choose from {', '.join(DISTANCES)}")
        self.branch = EmbeddingBranch(backbone, embedding_dim, mean, std, yolo_scale, input_norm, pool_grid, pooling, activation)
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
    if isinstance(deployed.backbone, CSPDarknet):
        return fuse_model(deployed)
    # torchvision backbones keep BatchNorm as separate modules; torch.fx folds each Conv2d+BN pair.
    return fx_fuse_conv_bn(deployed).eval()
