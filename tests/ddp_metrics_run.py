"""Validate fixed weights of the three families under one trainer preset; each rank writes its metrics.

``python tests/ddp_metrics_run.py fit DATA_ROOT STEPS`` trains each family a few steps in one
process and saves the weights beside the data (``DATA_ROOT/<family>.pt``).
``python tests/ddp_metrics_run.py TRAINER DATA_ROOT OUT`` (TRAINER: ``cpu`` or ``ddp_cpu``) builds
the trainer from ``configs/trainer/TRAINER.yaml`` (Hydra, as vloc-train does), seeds the weights,
runs ``trainer.validate`` for a detection, a multi-task segmentation and a Siamese module on the
tiny sets under DATA_ROOT (written by tests/test_ddp_metrics.py) and writes
``OUT/rank<R>.json``: the val metrics each rank holds after the epoch (what it logs, monitors and,
on rank 0, writes to metrics.json). Under ``ddp_cpu`` Lightning starts the second process by
running this script again.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import hydra
import lightning as L
import torch
from hydra import compose, initialize_config_dir
from lightning.pytorch.utilities import rank_zero_only

from vloc_train.data.detection_datamodule import DetectionDataModule
from vloc_train.data.pairs_datamodule import PairDataModule
from vloc_train.data.segmentation_datamodule import SegmentationDataModule
from vloc_train.lit.detect import DetectionModule
from vloc_train.lit.segment import SegmentationModule
from vloc_train.lit.siamese import SiameseModule
from vloc_train.run.spine import CONFIG_DIR

EVAL_BATCH = 3  # shards of 4 and 3 images on two ranks: a short last batch on each


def trainer_config(preset: str, out: Path):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=[f"trainer={preset}", f"paths.output_dir={out}"])
    return cfg.trainer


def families(data_root: Path):
    """(name, module, datamodule) of each family; seeded weights, the training settings of :func:`fit`."""
    torch.manual_seed(0)
    detection = DetectionModule(num_classes=3, class_names=["red", "green", "blue"], scale="n", imgsz=64,
                                optimizer="adamw", lr0=0.01, lrf=1.0, warmup_epochs=0.0)
    yield "detect", detection, DetectionDataModule(
        str(data_root / "detect" / "dataset.yaml"), imgsz=64, batch_size=2, eval_batch_size=EVAL_BATCH, num_workers=0,
        validate=False, mosaic=0.0, random_scale=0.0, translate=0.0, hsv_h=0.0, hsv_s=0.0, hsv_v=0.0, fliplr=0.0)
    torch.manual_seed(0)
    segmentation = SegmentationModule(seg_classes=3, det_classes=2, scale="n", head="psp", head_channels=16,
                                      input_size=[64, 96], optimizer="adamw", lr=0.01, momentum=0.9, warmup_epochs=0,
                                      bn_momentum=0.3)
    yield "segment", segmentation, SegmentationDataModule(str(data_root / "segment"), image_size=[64, 96], batch_size=2,
                                                          eval_batch_size=EVAL_BATCH, augment=False, validate=False)
    torch.manual_seed(0)
    siamese = SiameseModule(backbone="yolov5", embedding_dim=16, input_size=[32, 32], yolo_scale="n")
    yield "siamese", siamese, PairDataModule(data_dir=str(data_root / "pairs"), image_size=32, batch_size=2,
                                             eval_batch_size=EVAL_BATCH, augment=False, generate_if_missing=False,
                                             validate=False)


def fit(data_root: Path, steps: int) -> None:
    """A few single-process training steps per family, so validation scores lie away from 0 and 1; saves the weights."""
    for name, module, datamodule in families(data_root):
        trainer = L.Trainer(accelerator="cpu", devices=1, max_steps=steps, logger=False, enable_checkpointing=False,
                            enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
                            num_sanity_val_steps=0, deterministic=True)
        trainer.fit(module, datamodule=datamodule)
        torch.save(module.state_dict(), data_root / f"{name}.pt")


def validate(preset: str, data_root: Path, out: Path) -> None:
    config = trainer_config(preset, out)
    metrics: dict[str, dict] = {}
    for name, module, datamodule in families(data_root):
        module.load_state_dict(torch.load(data_root / f"{name}.pt", weights_only=True))
        trainer = hydra.utils.instantiate(config, logger=False, callbacks=[], enable_checkpointing=False,
                                          enable_progress_bar=False, enable_model_summary=False)
        trainer.validate(module, datamodule=datamodule, verbose=False)
        metrics[name] = {"world_size": trainer.world_size, **module.final_metrics["val"]}
    out.mkdir(parents=True, exist_ok=True)
    (out / f"rank{rank_zero_only.rank}.json").write_text(json.dumps(metrics, indent=2, sort_keys=True, default=float))


if __name__ == "__main__":
    if sys.argv[1] == "fit":
        fit(Path(sys.argv[2]), int(sys.argv[3]))
    else:
        validate(sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3]))
