"""A tiny YOLO dataset of coloured rectangles for the detection tests (no generator needed)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from vloc_runtime.detection import match_by_score

TOY_COLOURS = ((40, 40, 220), (40, 200, 40), (220, 60, 40))  # BGR per class
TOY_NAMES = ["red", "green", "blue"]


def make_toy_yolo_dataset(root: Path, counts: dict[str, int] | None = None, size: tuple[int, int] = (96, 128), seed: int = 0) -> Path:
    """Write ``root/images/{split}/*.png`` + ``root/labels/{split}/*.txt`` + ``root/dataset.yaml``; returns the YAML."""
    counts = counts or {"train": 16, "val": 6, "test": 6}
    rng = np.random.default_rng(seed)
    height, width = size
    for split, count in counts.items():
        (root / "images" / split).mkdir(parents=True, exist_ok=True)
        (root / "labels" / split).mkdir(parents=True, exist_ok=True)
        for index in range(count):
            image = np.clip(rng.normal(128, 12, (height, width, 3)), 0, 255).astype(np.uint8)
            lines = []
            for _ in range(int(rng.integers(1, 4))):
                cls = int(rng.integers(3))
                w, h = (int(v) for v in rng.integers(16, 40, 2))
                x, y = int(rng.integers(0, width - w)), int(rng.integers(0, height - h))
                cv2.rectangle(image, (x, y), (x + w - 1, y + h - 1), TOY_COLOURS[cls], -1)
                lines.append(f"{cls} {(x + w / 2) / width:.6f} {(y + h / 2) / height:.6f} {w / width:.6f} {h / height:.6f}")
            cv2.imwrite(str(root / "images" / split / f"{index:04d}.png"), image)
            (root / "labels" / split / f"{index:04d}.txt").write_text("\n".join(lines) + "\n")
    yaml_path = root / "dataset.yaml"
    splits = "".join(f"{split}: images/{split}\n" for split in counts)
    yaml_path.write_text(f"path: .\n{splits}nc: 3\nnames: {TOY_NAMES}\n")
    return yaml_path


def assert_same_detections(found, reference: np.ndarray, ious: np.ndarray) -> None:
    """Every runtime detection has a training-side twin (``reference`` rows: x1 y1 x2 y2 score class) with IoU >= 0.99 and the same score."""
    for row, column, iou in match_by_score(ious, found.scores, found.class_ids, reference[:, 5].astype(np.int64)):
        assert iou >= 0.99, "a runtime detection has no training-side twin"
        assert abs(found.scores[row] - reference[column, 4]) < 1e-4


def calibrate_batchnorm(module, images):
    """Set every BatchNorm's running statistics to those of ``images`` (one forward pass) and return the module in eval mode."""
    import torch

    module.train()
    for layer in module.modules():
        if isinstance(layer, torch.nn.BatchNorm2d):
            layer.momentum = 1.0
    with torch.no_grad():
        module.model(images)
    return module.eval()
