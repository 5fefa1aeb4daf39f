"""A tiny, self-made pairs dataset for the Siamese tests (no dependency on the synthetic world).

Each "place" is a smooth random texture; a same-place pair is two shifted, re-lit crops of
one texture, a different-place pair is crops of two textures. Easy enough that a small
network separates it in a few steps, hard enough that an untrained one does not.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def _texture(rng: np.random.Generator, size: int) -> np.ndarray:
    coarse = rng.integers(0, 256, size=(6, 6, 3), dtype=np.uint8)
    image = cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(image, (0, 0), 2.0)


def make_pairs_dataset(root: Path, places: int = 12, pairs_per_split: dict[str, int] | None = None, image_size: int = 48, seed: int = 0) -> Path:
    """Write images/ and train/val/test CSVs under ``root``; returns ``root``."""
    rng = np.random.default_rng(seed)
    pairs_per_split = pairs_per_split or {"train": 48, "val": 24, "test": 24}
    (root / "images").mkdir(parents=True, exist_ok=True)
    big = image_size + image_size // 4
    textures = [_texture(rng, big) for _ in range(places)]
    counter = 0

    def view(place: int) -> str:
        nonlocal counter
        top, left = rng.integers(0, big - image_size + 1, size=2)
        crop = textures[place][top : top + image_size, left : left + image_size].astype(np.float32)
        crop = np.clip(crop * rng.uniform(0.8, 1.2) + rng.normal(0, 4, crop.shape), 0, 255).astype(np.uint8)
        name = f"images/view_{counter:05d}.png"
        counter += 1
        cv2.imwrite(str(root / name), crop)
        return name

    for split, count in pairs_per_split.items():
        rows = ["image_a,image_b,label"]
        for index in range(count):
            place = int(rng.integers(places))
            if index % 2 == 0:
                rows.append(f"{view(place)},{view(place)},1")
            else:
                other = int((place + rng.integers(1, places)) % places)
                rows.append(f"{view(place)},{view(other)},0")
        (root / f"{split}.csv").write_text("\n".join(rows) + "\n")
    return root


SENTINEL_THRESHOLD = 123.0


def write_untrained_checkpoint(path: Path, data_dir: Path | None = None, seed: int = 0, experiment: str = "untrained",
                               calibrated: bool = False) -> Path:  # fmt: skip
    """An untrained Siamese YOLOv5 (16-d, 32 px) in Lightning's checkpoint layout with the vloc keys; its
    threshold is a sentinel no validation would choose.

    ``calibrated``: BatchNorm statistics taken from a few batches of noise. Freshly initialised ones make
    this network's eval-mode embedding the same for every image, which scores every pair alike.
    """
    import torch

    from vloc_train.lit.base import CHECKPOINT_CONFIG_KEY, CHECKPOINT_TARGET_KEY, CHECKPOINT_TASK_KEY
    from vloc_train.lit.siamese import SiameseModule

    torch.manual_seed(seed)
    module = SiameseModule(backbone="yolov5", embedding_dim=16, input_size=[32, 32], bn_momentum=0.1)
    module.distance_threshold.fill_(SENTINEL_THRESHOLD)
    if calibrated:
        for layer in module.modules():
            if isinstance(layer, torch.nn.BatchNorm2d):
                layer.momentum = None  # a plain average over the calibration batches
        with torch.no_grad():
            for _ in range(3):
                module.network.embed(torch.rand(8, 3, 32, 32))
        module.eval()
    data = {"_target_": "vloc_train.data.pairs_datamodule.PairDataModule", "data_dir": str(data_dir), "image_size": 32,
            "batch_size": 6, "augment": False, "generate_if_missing": False} if data_dir else {}  # fmt: skip
    checkpoint = {
        "state_dict": module.state_dict(),
        "hyper_parameters": dict(module.hparams),
        "pytorch-lightning_version": "2.5.0",
        "epoch": 0,
        "global_step": 0,
        CHECKPOINT_TASK_KEY: module.task,
        CHECKPOINT_TARGET_KEY: f"{SiameseModule.__module__}.{SiameseModule.__qualname__}",
        CHECKPOINT_CONFIG_KEY: {"data": data, "experiment_name": experiment} if data else {},
    }
    torch.save(checkpoint, path)
    return path
