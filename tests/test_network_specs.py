"""Networks named by Hydra ``_target_`` specs (model.network, model.backbone) instead of hand tables.

A network that is only a constructor plus a config trains, exports its family and rebuilds from a
checkpoint; the built-in names keep working for Python callers, overrides and old checkpoints; the
model configs name their constructors and agree with their ``architecture``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf
from vloc_runtime.subcommands import CommandError

from vloc_train.lit.base import CHECKPOINT_TARGET_KEY, CHECKPOINT_TASK_KEY, load_module_from_checkpoint
from vloc_train.lit.detect import DetectionModule
from vloc_train.lit.siamese import SiameseModule
from vloc_train.losses.yolov5_detection import AnchorDetectionLoss
from vloc_train.models.blocks import count_parameters
from vloc_train.models.detectors import BUILT_IN_ARCHITECTURES, network_spec
from vloc_train.models.siamese import BUILT_IN_BACKBONES, EmbeddingBranch, build_backbone, fused_branch
from vloc_train.models.yolov3_tiny import YoloV3Tiny
from vloc_train.run.spine import CONFIG_DIR

TINY = {"_target_": "vloc_train.models.yolov3_tiny.YoloV3Tiny"}  # a bare constructor, no builder


def _save_and_reload(module, path: Path):
    """What vloc-eval / vloc-export do with a checkpoint: class and hyperparameters from the file."""
    torch.save({"hyper_parameters": dict(module.hparams), "state_dict": module.state_dict(),
                CHECKPOINT_TASK_KEY: module.task, CHECKPOINT_TARGET_KEY: f"{type(module).__module__}.{type(module).__qualname__}"},
               path)  # fmt: skip
    return load_module_from_checkpoint(path, module.task)


def test_a_constructor_and_a_name_make_a_new_architecture(tmp_path: Path) -> None:
    # YoloV3Tiny takes no scale (or head, structure, ...): those stay at their defaults
    module = DetectionModule(num_classes=3, imgsz=64, architecture="tiny_custom", network=TINY)
    assert isinstance(module.model, YoloV3Tiny) and count_parameters(module.model) == count_parameters(YoloV3Tiny(3))
    assert isinstance(module.criterion, AnchorDetectionLoss)  # the loss follows the head
    description = json.loads(module.export_metadata()["architecture"])
    assert description == {"family": "tiny_custom", "scale": "n", "box_loss": "ciou",
                           "head": "anchor-based (objectness x class scores)", "network": TINY["_target_"]}  # fmt: skip
    reloaded = _save_and_reload(module, tmp_path / "custom.ckpt")
    assert reloaded.hparams.network == TINY and isinstance(reloaded.model, YoloV3Tiny)
    for name, tensor in module.state_dict().items():
        assert torch.equal(tensor, reloaded.state_dict()[name])


def test_options_a_constructor_does_not_take_are_refused_unless_default() -> None:
    with pytest.raises(CommandError, match="model.head 'gdetect' does not apply for architecture tiny_custom; allowed: detect"):
        DetectionModule(num_classes=3, imgsz=64, architecture="tiny_custom", head="gdetect", network=TINY)
    with pytest.raises(CommandError, match="model.scale 'tiny' does not apply for architecture tiny_custom; allowed: n"):
        DetectionModule(num_classes=3, imgsz=64, architecture="tiny_custom", scale="tiny", network=TINY)
    with pytest.raises(CommandError, match="model.network sets scale, which the module passes itself"):
        DetectionModule(num_classes=3, imgsz=64, architecture="v5", network={"_target_": "vloc_train.models.yolov5.YoloV5Detector", "scale": "s"})


@pytest.mark.parametrize(
    "architecture, network, message",
    [
        ("yolov5", {"_target_": "vloc_train.models.detectors.yolov8_network"}, "model.architecture 'yolov5' disagrees with model.network._target_"),
        ("yolov8", TINY, "is not the yolov8 builder; give this architecture a name of its own"),
        ("mine", {"_target_": "vloc_train.nowhere.Net"}, r"cannot be imported \(vloc_train has no 'nowhere'\)"),
        ("mine", {"_target_": "nowhere_at_all.Net"}, r"cannot be imported \(No module named 'nowhere_at_all'\)"),
        ("mine", {"_target_": "vloc_train.models.yolov3_tiny.Nope"}, "vloc_train.models.yolov3_tiny has no 'Nope'"),
        ("mine", {"scale": "n"}, "model.network must be a mapping with _target_"),
    ],
)
def test_bad_network_specs_are_refused_in_one_line(architecture: str, network: dict, message: str) -> None:
    with pytest.raises(CommandError, match=message):
        DetectionModule(num_classes=3, imgsz=64, architecture=architecture, network=network)


def test_old_checkpoints_without_a_network_spec_rebuild_the_same_network(tmp_path: Path) -> None:
    module = DetectionModule(num_classes=3, imgsz=64, architecture="yolov5", scale="n")
    assert module.hparams.network == {"_target_": "vloc_train.models.detectors.yolov5_network"}
    old = dict(module.hparams)
    del old["network"]  # a checkpoint written before network specs
    rebuilt = DetectionModule(**old)
    assert list(rebuilt.state_dict()) == list(module.state_dict())
    assert rebuilt.export_metadata()["architecture"] == module.export_metadata()["architecture"]
    # the hyperparameters stay plain, so checkpoints load with weights_only
    path = tmp_path / "plain.ckpt"
    torch.save({"hyper_parameters": dict(module.hparams)}, path)
    assert torch.load(path, weights_only=True)["hyper_parameters"]["network"] == module.hparams.network


def _model_configs() -> dict[str, dict]:
    GlobalHydra.instance().clear()
    found = {}
    with initialize_config_dir(version_base="1.3", config_dir=str(CONFIG_DIR)):
        for path in sorted((CONFIG_DIR / "model").glob("*.yaml")):
            cfg = compose("train", overrides=[f"model={path.stem}"])
            found[path.stem] = OmegaConf.to_container(cfg.model, resolve=False)
    return found


def test_every_model_config_names_its_network_constructor() -> None:
    configs = _model_configs()
    detection = {name: c for name, c in configs.items() if c["_target_"] == "vloc_train.lit.detect.DetectionModule"}
    siamese = {name: c for name, c in configs.items() if c["_target_"] == "vloc_train.lit.siamese.SiameseModule"}
    assert len(detection) >= 11 and len(siamese) == 5
    for name, config in {**detection, **siamese}.items():
        assert config.get("_recursive_") is False, f"{name}: the network spec must reach the module unbuilt"
    families = set()
    for name, config in detection.items():
        assert network_spec(config["network"], config["architecture"]) == config["network"], name
        families.add(config["architecture"])
    assert families == set(BUILT_IN_ARCHITECTURES)
    assert {c["backbone"]["_target_"].rsplit(".", 1)[1] for c in siamese.values()} == {f"{n}_backbone" for n in BUILT_IN_BACKBONES}


def test_a_built_in_backbone_name_still_overrides_the_spec() -> None:
    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=str(CONFIG_DIR)):
        cfg = compose("train", overrides=["model=siamese_yolov5", "model.backbone=alexnet", "model.embedding_dim=8"])
    import hydra

    module = hydra.utils.instantiate(cfg.model, _convert_="all")
    assert module.hparams.backbone == "alexnet" and module.export_metadata()["backbone"] == "alexnet"


@pytest.mark.parametrize("name", ["yolov5", "alexnet"])
def test_backbone_spec_and_name_build_the_same_branch(name: str) -> None:
    spec = {"_target_": f"vloc_train.models.siamese.{name}_backbone"}
    by_spec, by_name = build_backbone(spec, "n"), build_backbone(name, "n")
    assert by_spec[1] == by_name[1] and count_parameters(by_spec[0]) == count_parameters(by_name[0])
    module = SiameseModule(backbone=spec, embedding_dim=8, input_size=[64, 64], yolo_scale="n")
    assert module.export_metadata()["backbone"] == name  # the metadata keeps the short name
    branch = module.network.branch.eval()
    image = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.allclose(fused_branch(branch)(image), branch(image), atol=1e-5)


def test_a_backbone_outside_the_built_ins_and_bad_ones() -> None:
    custom = {"_target_": "tests_backbone_constructor.small_backbone"}
    with pytest.raises(CommandError, match="cannot be imported"):
        build_backbone(custom)
    branch = EmbeddingBranch({"_target_": "vloc_train.models.siamese.resnet18_backbone"}, embedding_dim=4)
    assert branch.backbone_name == "resnet18"
    with pytest.raises(ValueError, match="unknown Siamese backbone 'vgg16'; choose from yolov5, resnet18"):
        build_backbone("vgg16")
    with pytest.raises(ValueError, match="must return \\(nn.Module, output channels\\)"):
        build_backbone({"_target_": "torchvision.models.resnet18"})
