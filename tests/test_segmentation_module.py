"""SegmentationModule under a Lightning Trainer: it learns, checkpoints load weights-only, mismatches are refused."""

from __future__ import annotations

import sys
from pathlib import Path

import lightning as L
import pytest
import torch
from vloc_runtime.formats import FormatError

from vloc_train.data.segmentation_datamodule import SegmentationDataModule
from vloc_train.lit.segment import SegmentationModule

sys.path.insert(0, str(Path(__file__).parent))
from test_segmentation_datamodule import BOX_NAMES, CLASS_NAMES, make_dataset  # noqa: E402


def _trainer(epochs: int, tmp_path: Path, checkpoint: bool = False) -> L.Trainer:
    return L.Trainer(max_epochs=epochs, accelerator="cpu", logger=False, enable_checkpointing=checkpoint,
                     default_root_dir=str(tmp_path), enable_progress_bar=False, enable_model_summary=False,
                     num_sanity_val_steps=0, deterministic=True)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("segmodule"), {"train": 8, "val": 2, "test": 2})


def _module(**kwargs) -> SegmentationModule:
    settings = dict(seg_classes=None, det_classes=None, scale="n", head="psp", head_channels=16, optimizer="adamw",
                    lr=0.01, momentum=0.9, warmup_epochs=0, input_size=[64, 96], bn_momentum=0.3)
    settings.update(kwargs)
    return SegmentationModule(**settings)


@pytest.mark.slow
def test_fit_learns_fills_dataset_facts_and_reloads_weights_only(tmp_path: Path, dataset: Path) -> None:
    L.seed_everything(0)
    datamodule = SegmentationDataModule(str(dataset), image_size=[64, 96], batch_size=4, augment=False)
    module = _module()
    # 60 steps: after 12 the result hung on the thread count (mIoU 0.45 on 2 threads, 0.31 on 1, where only
    # the ground class is found); after 60 both find the squares and discs (0.61 and 0.74).
    trainer = _trainer(30, tmp_path)
    trainer.fit(module, datamodule)
    # class counts and names came from the dataset and are kept in the hyperparameters
    assert module.hparams.seg_classes == 3 and module.hparams.det_classes == 2
    assert module.hparams.class_names == CLASS_NAMES and module.hparams.box_names == BOX_NAMES
    val = module.final_metrics["val"]
    assert {"miou", "pixel_acc", "iou_ground", "precision", "recall", "map50", "map50_95"} <= set(val)
    assert val["pixel_acc"] > 0.94  # the ground class alone is ~88% of the pixels; the squares must be found too
    assert val["miou"] > 0.5 and val["iou_square"] > 0.4
    path = tmp_path / "m.ckpt"
    trainer.save_checkpoint(path)
    checkpoint = torch.load(path, weights_only=True)
    assert checkpoint["hyper_parameters"]["seg_classes"] == 3
    restored = SegmentationModule.load_from_checkpoint(path, weights_only=True)
    restored.eval()
    module.eval()
    image = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        assert torch.allclose(restored(image)["seg"], module(image)["seg"], atol=1e-5)


def test_class_count_of_checkpoint_vs_dataset_is_refused(tmp_path: Path) -> None:
    other = make_dataset(tmp_path / "other", {"train": 2, "val": 1, "test": 1})
    text = (other / "dataset.yaml").read_text()
    text = text.replace("nc: 3", "nc: 4").replace("[ground, square, disc]", "[ground, square, disc, ring]")
    (other / "dataset.yaml").write_text(text.replace("- [30, 40, 220]\n", "- [30, 40, 220]\n- [0, 200, 0]\n"))
    module = _module(seg_classes=3, det_classes=2)  # e.g. rebuilt from a 3-class checkpoint
    with pytest.raises(FormatError, match=r"dataset.yaml: the model has seg_classes=3 .* the dataset has 4 \(ground, square, disc, ring\)"):
        _trainer(1, tmp_path).test(module, SegmentationDataModule(str(other), image_size=[64, 96]))


def test_detection_only_mode_reports_detection_metrics(tmp_path: Path, dataset: Path) -> None:
    module = _module(seg_classes=0, det_classes=2)
    assert module.monitor == "val/map50_95" and module.network.segment is None
    datamodule = SegmentationDataModule(str(dataset), image_size=[64, 96], batch_size=4, augment=False, with_masks=False)
    trainer = _trainer(1, tmp_path)
    trainer.fit(module, datamodule)
    assert set(module.final_metrics["val"]) == {"precision", "recall", "map50", "map50_95"}
    assert module.export_output_names() == ["detections"]
    assert "class_names" in module.export_metadata()


def test_input_size_mismatch_is_explained(tmp_path: Path, dataset: Path) -> None:
    module = _module(input_size=[64, 64])
    with pytest.raises(ValueError, match=r"input_size \[64, 64\] differs from the datamodule's image_size \[64, 96\]"):
        _trainer(1, tmp_path).fit(module, SegmentationDataModule(str(dataset), image_size=[64, 96]))
