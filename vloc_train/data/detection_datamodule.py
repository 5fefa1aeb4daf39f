"""YOLO-format detection data for the YOLOv8 family: a Lightning DataModule.

Reads a YOLO dataset YAML through :mod:`vloc_train.data.formats.yolo` (pose rows are
fine: only ``cls cx cy w h`` is used) after running the validator. Evaluation images are
letterboxed with the runtime's own :func:`vloc_runtime.detection.letterbox`, so training
and deployment see the same pixels. Training adds ultralytics-style augmentation: mosaic
of four images (switched off for the last ``close_mosaic`` epochs), random scale and
translation, HSV jitter and flips.

A batch is ``(images (B, 3, S, S) float RGB 0-1, targets (M, 6) [image, cls, cx, cy, w, h]
normalised to the network input, metas)``; each meta has the image path, its letterbox
(to map predictions back to original pixels) and its original-pixel boxes.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import cv2
import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from vloc_runtime.detection import PAD_VALUE, LetterboxInfo, letterbox
from vloc_runtime.formats import FormatError
from vloc_runtime.subcommands import CommandError

from vloc_train.data.formats.yolo import read_yolo_dataset

log = logging.getLogger(__name__)
MAX_STRIDE = 32  # the largest stride of every detector here; image sizes must be a multiple


def round_image_size(imgsz: int, stride: int = MAX_STRIDE) -> int:
    """``imgsz`` rounded up to a multiple of ``stride`` (with a warning when it changes)."""
    if imgsz <= 0:
        raise CommandError(f"data.imgsz must be positive, got {imgsz}")
    rounded = int(math.ceil(imgsz / stride) * stride)
    if rounded != imgsz:
        log.warning("imgsz %d is not a multiple of the largest stride %d; using %d", imgsz, stride, rounded)
    return rounded


def letterbox_tuple(info: LetterboxInfo) -> tuple[float, float, float, int, int]:
    """A plain tuple (batches must hold no frozen dataclasses for Lightning's device transfer)."""
    return (info.scale, info.pad_x, info.pad_y, info.original_height, info.original_width)


def read_bgr(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FormatError(path, "cannot decode image (missing, corrupt or not an image)")
    return image


class DetectionDataset(Dataset):
    """Images with YOLO boxes; ``augment`` turns on mosaic / affine / HSV / flips."""

    def __init__(
        self,
        images: list[Path],
        labels: list[np.ndarray],
        imgsz: int,
        augment: bool = False,
        mosaic: float = 1.0,
        degrees_scale: float = 0.5,
        translate: float = 0.1,
        hsv: tuple[float, float, float] = (0.015, 0.7, 0.4),
        fliplr: float = 0.5,
        flipud: float = 0.0,
        cache: bool = False,
        seed: int = 0,
    ):
        self.images, self.labels, self.imgsz, self.augment = images, labels, imgsz, augment
        self.mosaic, self.scale, self.translate, self.hsv, self.fliplr, self.flipud = mosaic, degrees_scale, translate, hsv, fliplr, flipud
        self.seed = seed
        # Shared with the worker processes (forked after it is created): 1 = mosaic on, and the epoch for seeding.
        self.state = torch.tensor([1, 0], dtype=torch.int64).share_memory_()
        self.cache: list[np.ndarray | None] = [None] * len(images)
        if cache:
            for index in range(len(images)):
                self.cache[index] = self.load_resized(index)[0]

    def __len__(self) -> int:
        return len(self.images)

    def set_epoch(self, epoch: int, mosaic_on: bool) -> None:
        self.state[0] = int(mosaic_on)
        self.state[1] = epoch

    def load_resized(self, index: int) -> tuple[np.ndarray, tuple[int, int]]:
        """The image resized so its longer side is ``imgsz`` (used by mosaic and the affine path)."""
        if self.cache[index] is not None:
            image = self.cache[index]
            original = self.original_shape(index)
            return image, original
        image = read_bgr(self.images[index])
        height, width = image.shape[:2]
        ratio = self.imgsz / max(height, width)
        if ratio != 1:
            image = cv2.resize(image, (int(round(width * ratio)), int(round(height * ratio))), interpolation=cv2.INTER_LINEAR)
        self._shapes = getattr(self, "_shapes", {})
        self._shapes[index] = (height, width)
        return image, (height, width)

    def original_shape(self, index: int) -> tuple[int, int]:
        shapes = getattr(self, "_shapes", {})
        if index not in shapes:
            shapes[index] = read_bgr(self.images[index]).shape[:2]
            self._shapes = shapes
        return shapes[index]

    def boxes_pixels(self, index: int, width: float, height: float) -> tuple[np.ndarray, np.ndarray]:
        rows = self.labels[index]
        classes = rows[:, 0].astype(np.int64)
        cx, cy, w, h = rows[:, 1] * width, rows[:, 2] * height, rows[:, 3] * width, rows[:, 4] * height
        return classes, np.stack((cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2), 1).reshape(-1, 4)

    def __getitem__(self, index: int):
        size = self.imgsz
        if not self.augment:
            image = read_bgr(self.images[index])
            height, width = image.shape[:2]
            padded, info = letterbox(image, (size, size))
            classes, boxes = self.boxes_pixels(index, width, height)
            boxes_input = boxes * info.scale + np.array([info.pad_x, info.pad_y] * 2)
            meta = {"path": str(self.images[index]), "letterbox": letterbox_tuple(info), "boxes_xyxy": boxes, "class_ids": classes}
            return self.to_sample(padded, classes, boxes_input, meta)
        rng = np.random.default_rng([self.seed, int(self.state[1]), index])
        if self.state[0] and rng.random() < self.mosaic:
            image, classes, boxes = self.load_mosaic(index, rng)
        else:
            image, (height, width) = self.load_resized(index)
            classes, boxes = self.boxes_pixels(index, image.shape[1], image.shape[0])
            canvas = np.full((size, size, 3), PAD_VALUE, np.uint8)
            top, left = (size - image.shape[0]) // 2, (size - image.shape[1]) // 2
            canvas[top : top + image.shape[0], left : left + image.shape[1]] = image
            image, boxes = canvas, boxes + np.array([left, top, left, top])
        image, classes, boxes = self.random_affine(image, classes, boxes, rng, border=size // 2 if image.shape[0] > size else 0)
        image = self.augment_hsv(image, rng)
        if rng.random() < self.fliplr:
            image = image[:, ::-1]
            boxes = boxes.copy()
            boxes[:, [0, 2]] = size - boxes[:, [2, 0]]
        if rng.random() < self.flipud:
            image = image[::-1]
            boxes = boxes.copy()
            boxes[:, [1, 3]] = size - boxes[:, [3, 1]]
        meta = {"path": str(self.images[index]), "letterbox": (1.0, 0.0, 0.0, size, size), "boxes_xyxy": boxes, "class_ids": classes}
        return self.to_sample(np.ascontiguousarray(image), classes, boxes, meta)

    def load_mosaic(self, index: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Four images around a random centre on a 2S x 2S canvas (ultralytics' mosaic)."""
        size = self.imgsz
        centre_x, centre_y = (int(rng.uniform(size / 2, 3 * size / 2)) for _ in range(2))
        indices = [index, *rng.integers(0, len(self), 3).tolist()]
        canvas = np.full((2 * size, 2 * size, 3), PAD_VALUE, np.uint8)
        all_classes, all_boxes = [], []
        for position, image_index in enumerate(indices):
            image, _ = self.load_resized(image_index)
            h, w = image.shape[:2]
            if position == 0:  # top left
                x1a, y1a, x2a, y2a = max(centre_x - w, 0), max(centre_y - h, 0), centre_x, centre_y
                x1b, y1b, x2b, y2b = w - (x2a - x1a), h - (y2a - y1a), w, h
            elif position == 1:  # top right
                x1a, y1a, x2a, y2a = centre_x, max(centre_y - h, 0), min(centre_x + w, 2 * size), centre_y
                x1b, y1b, x2b, y2b = 0, h - (y2a - y1a), min(w, x2a - x1a), h
            elif position == 2:  # bottom left
                x1a, y1a, x2a, y2a = max(centre_x - w, 0), centre_y, centre_x, min(2 * size, centre_y + h)
                x1b, y1b, x2b, y2b = w - (x2a - x1a), 0, w, min(y2a - y1a, h)
            else:  # bottom right
                x1a, y1a, x2a, y2a = centre_x, centre_y, min(centre_x + w, 2 * size), min(2 * size, centre_y + h)
                x1b, y1b, x2b, y2b = 0, 0, min(w, x2a - x1a), min(y2a - y1a, h)
            canvas[y1a:y2a, x1a:x2a] = image[y1b:y2b, x1b:x2b]
            classes, boxes = self.boxes_pixels(image_index, w, h)
            all_classes.append(classes)
            all_boxes.append(boxes + np.array([x1a - x1b, y1a - y1b] * 2))
        boxes = np.concatenate(all_boxes).reshape(-1, 4)
        boxes = boxes.clip(0, 2 * size)
        return canvas, np.concatenate(all_classes), boxes

    def random_affine(self, image, classes, boxes, rng, border: int = 0):
        """Random scale and translation into an S x S output (from a 2S mosaic canvas when ``border``)."""
        size = self.imgsz
        height, width = image.shape[:2]
        scale = rng.uniform(1 - self.scale, 1 + self.scale)
        # centre -> scale -> translate to the output centre (+ jitter)
        matrix = np.array([[scale, 0, 0], [0, scale, 0]], dtype=np.float64)
        matrix[0, 2] = -width / 2 * scale + rng.uniform(0.5 - self.translate, 0.5 + self.translate) * size
        matrix[1, 2] = -height / 2 * scale + rng.uniform(0.5 - self.translate, 0.5 + self.translate) * size
        warped = cv2.warpAffine(image, matrix, (size, size), flags=cv2.INTER_LINEAR, borderValue=(PAD_VALUE,) * 3)
        if len(boxes) == 0:
            return warped, classes, boxes
        new_boxes = boxes * scale + np.array([matrix[0, 2], matrix[1, 2]] * 2)
        clipped = new_boxes.clip(0, size)
        area_before = np.prod(new_boxes[:, 2:] - new_boxes[:, :2], 1)
        wh = clipped[:, 2:] - clipped[:, :2]
        # Drop boxes cut to slivers: < 2 px wide/high or under 10% of their visible area.
        keep = (wh[:, 0] > 2) & (wh[:, 1] > 2) & (np.prod(wh, 1) > 0.1 * np.maximum(area_before, 1e-9))
        return warped, classes[keep], clipped[keep]

    def augment_hsv(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        gains = rng.uniform(-1, 1, 3) * np.array(self.hsv) + 1
        hue, saturation, value = cv2.split(cv2.cvtColor(image, cv2.COLOR_BGR2HSV))
        lut = np.arange(256, dtype=np.float64)
        lut_hue = ((lut * gains[0]) % 180).astype(np.uint8)
        lut_sat = np.clip(lut * gains[1], 0, 255).astype(np.uint8)
        lut_val = np.clip(lut * gains[2], 0, 255).astype(np.uint8)
        merged = cv2.merge((cv2.LUT(hue, lut_hue), cv2.LUT(saturation, lut_sat), cv2.LUT(value, lut_val)))
        return cv2.cvtColor(merged, cv2.COLOR_HSV2BGR)

    def to_sample(self, image_bgr: np.ndarray, classes: np.ndarray, boxes_xyxy: np.ndarray, meta: dict):
        size = self.imgsz
        tensor = torch.from_numpy(np.ascontiguousarray(image_bgr[:, :, ::-1].transpose(2, 0, 1))).float().div_(255.0)
        boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
        xywh = np.stack(((boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2, boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]), 1) / size
        targets = torch.from_numpy(np.concatenate((np.asarray(classes, np.float64).reshape(-1, 1), xywh), 1)).float()
        return tensor, targets, meta


def collate_detection(samples):
    images = torch.stack([sample[0] for sample in samples])
    targets = [torch.cat((torch.full((len(t), 1), float(i)), t), 1) for i, (_, t, _) in enumerate(samples)]
    return images, torch.cat(targets) if targets else torch.zeros(0, 6), [sample[2] for sample in samples]


class DetectionDataModule(L.LightningDataModule):
    """YOLO dataset YAML -> train / val / test loaders for the YOLOv8 family.

    Args:
        dataset_yaml: the dataset YAML (``path, train, val, test, names``).
        imgsz: square network input; rounded up to a multiple of 32 with a warning.
        close_mosaic: mosaic off for the last N epochs (the module calls :meth:`set_epoch`).
        cache: keep resized training images in RAM (shared by forked workers).
        validate: run ``vloc_train.data.validate`` first and refuse data that fails it.
        max_images: use only the first N images of each split (quick runs and tests).
        generate_if_missing: render the synthetic world's ``preset`` into the YAML's folder first.
    """

    def __init__(
        self,
        dataset_yaml: str = "datasets/markers/dataset.yaml",
        imgsz: int = 640,
        batch_size: int = 8,
        eval_batch_size: int | None = None,
        num_workers: int = 2,
        mosaic: float = 1.0,
        close_mosaic: int = 10,
        random_scale: float = 0.5,
        translate: float = 0.1,
        hsv_h: float = 0.015,
        hsv_s: float = 0.7,
        hsv_v: float = 0.4,
        fliplr: float = 0.5,
        flipud: float = 0.0,
        cache: bool = False,
        validate: bool = True,
        max_images: int | None = None,
        seed: int = 0,
        generate_if_missing: bool = False,
        preset: str = "markers",
        generate_seed: int = 0,
        generate_size: str = "small",
    ):
        super().__init__()
        self.save_hyperparameters()
        self.imgsz = round_image_size(imgsz)
        self.datasets: dict[str, DetectionDataset] = {}
        self.names: list[str] = []

    @property
    def num_classes(self) -> int:
        return len(self.names)

    def _split(self, dataset, split: str, augment: bool) -> DetectionDataset | None:
        if split not in dataset.splits:
            return None
        images = dataset.images(split)
        if self.hparams.max_images:
            images = images[: self.hparams.max_images]
        if not images:
            raise CommandError(f"{dataset.yaml_path}: split {split!r} has no images (looked in {', '.join(map(str, dataset.splits[split]))})")
        labels = [dataset.labels(image)[:, :5] for image in images]
        hp = self.hparams
        return DetectionDataset(
            images, labels, self.imgsz, augment=augment, mosaic=hp.mosaic, degrees_scale=hp.random_scale, translate=hp.translate,
            hsv=(hp.hsv_h, hp.hsv_s, hp.hsv_v), fliplr=hp.fliplr, flipud=hp.flipud, cache=hp.cache and augment, seed=hp.seed,
        )  # fmt: skip

    def setup(self, stage: str | None = None) -> None:
        if self.datasets:
            return
        yaml_path = Path(self.hparams.dataset_yaml)
        if not yaml_path.exists() and self.hparams.generate_if_missing:
            from vloc_train.data.synth import generate

            log.info("rendering the synthetic %s set into %s", self.hparams.preset, yaml_path.parent)
            generate(self.hparams.preset, yaml_path.parent, seed=self.hparams.generate_seed, size=self.hparams.generate_size)
        if not yaml_path.exists():
            raise CommandError(f"dataset YAML {yaml_path} not found; generate it with `vloc-data generate markers --out {yaml_path.parent}`")
        if self.hparams.validate:
            from vloc_train.data.validate import require_valid

            require_valid(yaml_path, progress=False)
        dataset = read_yolo_dataset(yaml_path)
        self.names = list(dataset.names)
        for split, augment in (("train", True), ("val", False), ("test", False)):
            built = self._split(dataset, split, augment)
            if built is not None:
                self.datasets[split] = built
        if "train" not in self.datasets:
            raise CommandError(f"{yaml_path}: no 'train' split")
        if "val" not in self.datasets:
            raise CommandError(f"{yaml_path}: no 'val' split (validation drives checkpointing)")

    def set_epoch(self, epoch: int, max_epochs: int) -> None:
        """Called by the module at each training epoch start: reseeds augmentation, closes mosaic."""
        mosaic_on = epoch < max_epochs - self.hparams.close_mosaic
        if "train" in self.datasets:
            if epoch == max_epochs - self.hparams.close_mosaic and self.hparams.mosaic > 0:
                log.info("closing mosaic for the last %d epochs", self.hparams.close_mosaic)
            self.datasets["train"].set_epoch(epoch, mosaic_on)

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        workers = self.hparams.num_workers
        return DataLoader(
            self.datasets[split], batch_size=self.hparams.batch_size if shuffle else (self.hparams.eval_batch_size or self.hparams.batch_size),
            shuffle=shuffle, num_workers=workers, persistent_workers=workers > 0, collate_fn=collate_detection,
            generator=torch.Generator().manual_seed(self.hparams.seed) if shuffle else None, drop_last=False,
        )  # fmt: skip

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", False)

    def test_dataloader(self) -> DataLoader:
        split = "test" if "test" in self.datasets else "val"
        return self._loader(split, False)
