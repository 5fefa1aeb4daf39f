"""A tiny VlocModule and random-data datamodule for testing the spine without any real task.

The "task" is to tell images with a brightened red channel from plain noise: learnable in
a few steps, so metrics move and checkpoints differ between epochs.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, TensorDataset

from vloc_train.lit.base import VlocModule
from vloc_train.models.blocks import Conv, fuse_model


def auc_roc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Mann-Whitney U form of ROC AUC (ties count half)."""
    positives, negatives = scores[labels == 1], scores[labels == 0]
    if len(positives) == 0 or len(negatives) == 0:
        return 0.5
    greater = (positives[:, None] > negatives[None, :]).sum() + 0.5 * (positives[:, None] == negatives[None, :]).sum()
    return float(greater / (len(positives) * len(negatives)))


class TinyNet(nn.Module):
    def __init__(self, width: int = 8):
        super().__init__()
        self.features = nn.Sequential(Conv(3, width, 3, 2), Conv(width, width, 3, 2))
        self.head = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(width, 1))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.head(self.features(images))).squeeze(1)


class TinyModule(VlocModule):
    task = "siamese"
    monitor = "val/auc_roc"
    monitor_mode = "max"

    def __init__(self, width: int = 8, lr: float = 0.05, image_size: int = 16, step_gamma: float = 0.5, dropout: float = 0.2,
                 step_delay_s: float = 0.0):  # fmt: skip
        super().__init__()
        self.save_hyperparameters()
        self.net = TinyNet(width)
        self.dropout = nn.Dropout(dropout)
        self._outputs: dict[str, list[tuple[torch.Tensor, torch.Tensor]]] = {"val": [], "test": []}

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.net(images)

    def training_step(self, batch, batch_idx):
        images, labels = batch
        if self.hparams.step_delay_s:
            time.sleep(self.hparams.step_delay_s)  # gives the kill-and-resume test time to kill mid-run
        # Dropout on the input makes the result depend on the RNG: resume must restore it.
        scores = self.net(self.dropout(images))
        loss = nn.functional.binary_cross_entropy(scores, labels.float())
        self.log("train/loss", loss, prog_bar=True)
        return loss

    def _eval_step(self, stage: str, batch) -> None:
        images, labels = batch
        self._outputs[stage].append((self.net(images).detach(), labels))

    def validation_step(self, batch, batch_idx):
        self._eval_step("val", batch)

    def test_step(self, batch, batch_idx):
        self._eval_step("test", batch)

    def _eval_epoch_end(self, stage: str) -> None:
        scores = torch.cat([s for s, _ in self._outputs[stage]]).cpu().numpy().astype(np.float64)
        labels = torch.cat([y for _, y in self._outputs[stage]]).cpu().numpy()
        self._outputs[stage].clear()
        metrics = {"auc_roc": auc_roc(scores, labels), "accuracy": float(((scores > 0.5) == labels).mean()), "mean_score": float(scores.mean())}
        self.final_metrics[stage] = metrics
        for key, value in metrics.items():
            self.log(f"{stage}/{key}", value, sync_dist=True)

    def on_validation_epoch_end(self):
        self._eval_epoch_end("val")

    def on_test_epoch_end(self):
        self._eval_epoch_end("test")

    def configure_optimizers(self):
        optimizer = torch.optim.SGD(self.parameters(), lr=self.hparams.lr, momentum=0.9)
        scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=1, gamma=self.hparams.step_gamma)
        return {"optimizer": optimizer, "lr_scheduler": scheduler}

    def export_model(self) -> nn.Module:
        import copy

        return fuse_model(copy.deepcopy(self.net).eval())

    def export_example_input(self, batch_size: int = 1) -> torch.Tensor:
        size = self.hparams.image_size
        return torch.rand(batch_size, 3, size, size)

    def export_output_names(self) -> list[str]:
        return ["score"]

    def export_metadata(self) -> dict[str, str]:
        return {"threshold": "0.5", "class_names": json.dumps(["green", "red"])}

    def save_plots(self, stage: str, directory: Path) -> list[Path]:
        import cv2

        path = directory / f"{stage}_score.png"
        image = np.full((8, 8, 3), int(255 * self.final_metrics[stage]["mean_score"]), dtype=np.uint8)
        cv2.imwrite(str(path), image)
        return [path]


class TinyDetectModule(TinyModule):
    """Same network, another task: its checkpoints must be refused by siamese runs."""

    task = "detect"
    monitor = "val/auc_roc"


class RandomImages(L.LightningDataModule):
    def __init__(self, samples: int = 96, image_size: int = 16, batch_size: int = 8, seed: int = 123, num_workers: int = 0, missing_file: str | None = None):
        super().__init__()
        self.samples, self.image_size, self.batch_size, self.seed = samples, image_size, batch_size, seed
        self.num_workers = num_workers
        self.missing_file = missing_file

    def _split(self, offset: int, count: int) -> TensorDataset:
        generator = torch.Generator().manual_seed(self.seed + offset)
        images = torch.rand(count, 3, self.image_size, self.image_size, generator=generator)
        labels = torch.randint(0, 2, (count,), generator=generator)
        # Positives get a brighter red channel: easy to learn, so metrics move within an epoch or two.
        images[:, 0] = (images[:, 0] + 0.04 * labels[:, None, None]).clamp(0, 1)
        return TensorDataset(images, labels)

    def setup(self, stage: str | None = None) -> None:
        if self.missing_file is not None and not Path(self.missing_file).exists():
            raise FileNotFoundError(f"{self.missing_file}: pairs file not found")
        self.train_set = self._split(0, self.samples)
        self.val_set = self._split(1, self.samples // 2)
        self.test_set = self._split(2, self.samples // 2)

    def train_dataloader(self):
        return DataLoader(self.train_set, batch_size=self.batch_size, shuffle=True, num_workers=self.num_workers)

    def val_dataloader(self):
        return DataLoader(self.val_set, batch_size=self.batch_size)

    def test_dataloader(self):
        return DataLoader(self.test_set, batch_size=self.batch_size)


class TinyPipeline:
    """A runtime pipeline in the convention of vloc_runtime: preprocess / infer / postprocess."""

    def __init__(self, model):
        self.model = model
        self.input_size = model.input_size

    def preprocess(self, image_bgr: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
        import cv2

        height, width = self.input_size
        resized = cv2.resize(image_bgr, (width, height))[:, :, ::-1].astype(np.float32) / 255.0
        return np.ascontiguousarray(resized.transpose(2, 0, 1)[None]), image_bgr.shape[:2]

    def infer(self, tensor: np.ndarray) -> list[np.ndarray]:
        return self.model.run(tensor)

    def postprocess(self, outputs: list[np.ndarray], context: tuple[int, int]) -> bool:
        return bool(outputs[0][0] > 0.5)


TinyModule.runtime_pipeline = "spine_fixtures:TinyPipeline"
