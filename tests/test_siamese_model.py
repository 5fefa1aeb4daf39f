"""Siamese backbones and the paper's head: shapes, parameter counts, fusion, distances."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from vloc_train.models.blocks import count_parameters
from vloc_train.models.siamese import (
    BUILT_IN_BACKBONES,
    EmbeddingBranch,
    SiameseNetwork,
    build_backbone,
    fused_branch,
    pair_distance,
)


def test_yolov5_backbone_matches_reference() -> None:
    backbone, channels = build_backbone("yolov5")
    assert channels == 512
    assert count_parameters(backbone) == 4_171_456  # REFERENCE.md, YOLOv5s layers 0-9
    with torch.no_grad():
        assert backbone.eval()(torch.zeros(1, 3, 224, 224)).shape == (1, 512, 7, 7)


@pytest.mark.parametrize(("name", "channels"), [("resnet18", 512), ("resnet50", 2048), ("alexnet", 256), ("googlenet", 1024)])
def test_torchvision_feature_channels(name: str, channels: int) -> None:
    backbone, reported = build_backbone(name)
    assert reported == channels
    with torch.no_grad():
        assert backbone.eval()(torch.zeros(1, 3, 128, 128)).shape[1] == channels


def test_head_is_the_papers() -> None:
    branch = EmbeddingBranch("yolov5", embedding_dim=1000)
    layers = list(branch.head.children())
    assert [type(layer) for layer in layers] == [nn.AdaptiveAvgPool2d, nn.Flatten, nn.Linear, nn.Sigmoid]
    assert (layers[2].in_features, layers[2].out_features) == (512, 1000)
    with torch.no_grad():
        out = branch.eval()(torch.rand(2, 3, 96, 96))
    assert out.shape == (2, 1000) and float(out.min()) >= 0.0 and float(out.max()) <= 1.0


def test_model_sizes_near_the_papers() -> None:
    # The paper: Siamese YOLOv5 18 MB, Siamese ResNet 98 MB (fp32 weights).
    yolo_mb = count_parameters(EmbeddingBranch("yolov5")) * 4 / 2**20
    resnet_mb = count_parameters(EmbeddingBranch("resnet50")) * 4 / 2**20
    assert 17 < yolo_mb < 19
    assert 95 < resnet_mb < 100


def test_unknown_backbone() -> None:
    with pytest.raises(ValueError, match="yolov5"):
        build_backbone("vgg16")
    assert set(BUILT_IN_BACKBONES) == {"yolov5", "resnet18", "resnet50", "alexnet", "googlenet"}


@pytest.mark.parametrize("name", ["yolov5", "resnet18"])
def test_fused_branch_equals_branch(name: str) -> None:
    torch.manual_seed(0)
    branch = EmbeddingBranch(name, embedding_dim=32, mean=[0.4, 0.5, 0.6], std=[0.2, 0.25, 0.3])
    branch.train()
    with torch.no_grad():  # move BatchNorm statistics away from their identity initial values
        for _ in range(2):
            branch(torch.rand(4, 3, 64, 64))
    branch.eval()
    deployed = fused_branch(branch)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in deployed.modules())
    x = torch.rand(3, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(deployed(x), branch(x), atol=1e-5, rtol=1e-4)
    assert branch.training is False and any(isinstance(m, nn.BatchNorm2d) for m in branch.modules())  # original untouched


def test_distances() -> None:
    a = torch.tensor([[3.0, 0.0], [1.0, 1.0]])
    b = torch.tensor([[0.0, 4.0], [2.0, 2.0]])
    torch.testing.assert_close(pair_distance(a, b, "euclidean"), torch.tensor([5.0, 2**0.5]))
    torch.testing.assert_close(pair_distance(a, b, "cosine"), torch.tensor([1.0, 0.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(pair_distance(a, b, "l2_euclidean"), torch.tensor([2**0.5, 0.0]), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="distance"):
        pair_distance(a, b, "manhattan")


def test_branches_share_weights() -> None:
    network = SiameseNetwork("alexnet", embedding_dim=16).eval()
    x = torch.rand(2, 3, 96, 96)
    with torch.no_grad():
        embedding_a, embedding_b, distance = network(x, x)
    torch.testing.assert_close(embedding_a, embedding_b)
    assert float(distance.max()) < 1e-5


def test_per_image_normalisation_removes_illumination() -> None:
    branch = EmbeddingBranch("alexnet", embedding_dim=8, input_norm="per_image").eval()
    image = torch.rand(1, 3, 96, 96) * 0.5
    with torch.no_grad():
        # A global gain and offset per channel (another time of day) leaves the embedding unchanged.
        relit = image * torch.tensor([1.5, 1.2, 0.9]).view(1, 3, 1, 1) + 0.1
        torch.testing.assert_close(branch(relit), branch(image), atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="per_image"):
        EmbeddingBranch("alexnet", input_norm="global")


def test_pool_grid_keeps_where_a_feature_is() -> None:
    """A feature map and its left/right mirror: one global average cannot tell them apart, a 1x2 grid can."""
    from vloc_train.models.siamese import EmbeddingHead

    torch.manual_seed(0)
    features = torch.zeros(1, 8, 2, 4)
    features[:, :, :, :2] = torch.rand(1, 8, 2, 2)  # all the content in the left half
    mirrored = features.flip(-1)
    paper, grid = EmbeddingHead(8, 16).eval(), EmbeddingHead(8, 16, pool_grid=(1, 2)).eval()
    with torch.no_grad():
        assert torch.equal(paper(features), paper(mirrored))
        assert float((grid(features) - grid(mirrored)).abs().max()) > 1e-3
    assert grid.linear.in_features == 16  # 8 channels x 2 cells
    with pytest.raises(ValueError, match="pool_grid"):
        EmbeddingHead(8, 16, pool_grid=(0, 2))


def test_gem_pooling_is_the_generalised_mean_and_the_linear_head_spans_both_signs() -> None:
    from vloc_train.models.siamese import EmbeddingHead, GeneralizedMeanPool

    torch.manual_seed(0)
    features = torch.rand(2, 4, 3, 5) + 0.01
    gem = GeneralizedMeanPool((1, 1))
    assert gem.p.item() == 3.0 and gem.p.requires_grad
    with torch.no_grad():
        expected = features.pow(3).mean(dim=(2, 3), keepdim=True).pow(1 / 3)
        torch.testing.assert_close(gem(features), expected)
        gem.p.fill_(1.0)
        torch.testing.assert_close(gem(features), features.mean(dim=(2, 3), keepdim=True))
        gem.p.fill_(60.0)  # towards the maximum
        torch.testing.assert_close(gem(features), features.amax(dim=(2, 3), keepdim=True), atol=0.05, rtol=0)
    paper, linear = EmbeddingHead(4, 32).eval(), EmbeddingHead(4, 32, activation="none").eval()
    with torch.no_grad():
        assert float(paper(features).min()) > 0  # the sigmoid's positive orthant
        assert float(linear(features).min()) < 0
        linear.linear.load_state_dict(paper.linear.state_dict())
        torch.testing.assert_close(torch.sigmoid(linear(features)), paper(features))
    with pytest.raises(ValueError, match="pooling"):
        EmbeddingHead(4, 8, pooling="max")
    with pytest.raises(ValueError, match="activation"):
        EmbeddingHead(4, 8, activation="relu")


@pytest.mark.parametrize("head", [{"pool_grid": [1, 2]}, {"pooling": "gem", "embedding_activation": "none"}])
def test_pool_grid_model_exports_and_the_runtime_embeds_alike(tmp_path, head) -> None:
    import numpy as np
    from vloc_runtime.embedding import SiameseEmbedder, prepare_image

    from vloc_train.export.onnx_export import export_onnx
    from vloc_train.lit.siamese import SiameseModule

    torch.manual_seed(0)
    module = SiameseModule(yolo_scale="n", embedding_dim=8, input_size=[32, 64], distance="l2_euclidean", **head).eval()
    embedder = SiameseEmbedder(export_onnx(module, tmp_path / "grid.onnx").path)
    images = np.random.default_rng(0).integers(0, 256, (2, 32, 64, 3), dtype=np.uint8)
    batch = torch.from_numpy(np.stack([prepare_image(image, (32, 64)) for image in images]))
    with torch.no_grad():
        expected = module.network.embed(batch).numpy()
    np.testing.assert_allclose(embedder.embed_batch(list(images)), expected, atol=1e-4)
