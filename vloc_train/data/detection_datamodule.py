"""YOLO-format detection data for the YOLOv8 family: a Lightning DataModule.

Reads a YOLO dataset YAML through :mod:`vloc_train.data.formats.yolo` (pose rows are
fine: only ``cls cx cy w h`` is used) after running the validator. Evaluation images are
letterboxed with the runtime's own :func:`vloc_runtime.detection.letterbox`, so training
and deployment see the same pixels. Training samples go through
:class:`vloc_train.data.augment.DetectAugment` (ultralytics-style mosaic of four images, switched
off for the last ``close_mosaic`` epochs, random scale and translation, HSV gains, flips), built
from this module's ``mosaic random_scale translate hsv_h hsv_s hsv_v fliplr flipud`` arguments
and drawn from ``sample_rng(seed, epoch, index)``.

With ``cache`` the training images are decoded and resized once, at setup, into RAM (up to
``cache_max_bytes``; the rest are decoded on use), and the forked loader workers share them: a
mosaic then costs no PNG decode at all. The cost is ``3 x imgsz x imgsz x (short / long side)``
bytes per image: 230 KB at 320 for 640 x 480 images, so 48 MB for the 210 training images of
``markers_small`` and 0.9 GB at 640 for 1,000 images.

A batch is ``(images (B, 3, S, S) uint8 RGB, targets (M, 6) [image, cls, cx, cy, w, h]
normalised to the network input, metas)``; the images are a channels-last view of (B, S, S, 3)
pixels, and the module turns them into floats 0-1 (:meth:`vloc_train.lit.detect.DetectionModule.network_input`),
so the loader moves and collates a quarter of the bytes and no transpose is made. Each meta has the image path, its index in the
split, its letterbox (to map predictions back to original pixels) and its original-pixel boxes.
Under DDP the val/test loaders hand each image to exactly one rank
(:func:`vloc_train.data.distributed.evaluation_sampler`).
"""

from __future__ import annotations

import functools
import logging
import math
import os
import time
from pathlib import Path

import cv2
import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from vloc_runtime.detection import PAD_VALUE, LetterboxInfo, letterbox
from vloc_runtime.formats import FormatError
from vloc_runtime.subcommands import CommandError

from vloc_train.data.augment import DetectAugment, sample_rng, yolo_boxes
from vloc_train.data.distributed import evaluation_sampler
from vloc_train.data.formats.yolo import read_yolo_dataset
from vloc_train.data.loaders import worker_context

log = logging.getLogger(__name__)
MAX_STRIDE = 32  # the largest stride of every detector here; image sizes must be a multiple
DEFAULT_CACHE_BYTES = 4 * 1024**3  # the RAM image cache's default budget (data.cache_max_bytes)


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


def lower_priority(increment: int, worker_id: int) -> None:
    """A loader worker's ``worker_init_fn``: raise its nice value by ``increment``."""
    os.nice(increment)


class DetectionDataset(Dataset):
    """Images with YOLO boxes; with ``augment`` (a :class:`DetectAugment`) each sample is augmented."""

    def __init__(
        self,
        images: list[Path],
        labels: list[np.ndarray],
        imgsz: int,
        augment: DetectAugment | None = None,
        cache: bool = False,
        seed: int = 0,
        cache_max_bytes: int = DEFAULT_CACHE_BYTES,
    ):
        self.images, self.labels, self.imgsz, self.augment = images, labels, imgsz, augment
        self.seed = seed
        # Shared with the worker processes (forked after it is created): 1 = mosaic on, and the epoch for seeding.
        self.state = torch.tensor([1, 0], dtype=torch.int64).share_memory_()
        self.cache: list[np.ndarray | None] = [None] * len(images)
        self._worker_threads_set = False
        if cache:
            self.fill_cache(cache_max_bytes)

    def fill_cache(self, max_bytes: int) -> int:
        """Decode and resize images into RAM in order until ``max_bytes`` would be passed; returns the bytes held."""
        started, held = time.perf_counter(), 0
        for index in range(len(self.images)):
            image = self.load_resized(index)[0]
            if held + image.nbytes > max_bytes:
                log.warning("image cache full at %d of %d images (%.0f MB, data.cache_max_bytes); the rest are decoded on use",
                            index, len(self.images), held / 1e6)  # fmt: skip
                break
            self.cache[index] = image
            held += image.nbytes
        cached = sum(image is not None for image in self.cache)
        log.info("cached %d training images in RAM: %.1f MB in %.1f s", cached, held / 1e6, time.perf_counter() - started)
        return held

    def __len__(self) -> int:
        return len(self.images)

    def set_epoch(self, epoch: int, mosaic_on: bool) -> None:
        self.state[0] = int(mosaic_on)
        self.state[1] = epoch

    def load_resized(self, index: int) -> tuple[np.ndarray, tuple[int, int]]:
        """The image resized so its longer side is ``imgsz`` (what the augmentation starts from)."""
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

    def load_labelled(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(resized image, YOLO rows): what :class:`DetectAugment` loads, for the sample and its mosaic partners."""
        return self.load_resized(index)[0], self.labels[index]

    def __getitem__(self, index: int):
        if not self._worker_threads_set:
            # In a loader worker, OpenCV's own thread pool (one thread per core) would compete with the
            # training process's torch threads for the same cores; one sample is a few ms of work anyway.
            if torch.utils.data.get_worker_info() is not None:
                cv2.setNumThreads(0)
            self._worker_threads_set = True
        size = self.imgsz
        if self.augment is None:
            image = read_bgr(self.images[index])
            height, width = image.shape[:2]
            padded, info = letterbox(image, (size, size))
            classes, boxes = yolo_boxes(self.labels[index], width, height)
            boxes_input = boxes * info.scale + np.array([info.pad_x, info.pad_y] * 2)
            meta = {"path": str(self.images[index]), "index": index, "letterbox": letterbox_tuple(info), "boxes_xyxy": boxes,
                    "class_ids": classes}
            return self.to_sample(padded, classes, boxes_input, meta)
        rng = sample_rng(self.seed, int(self.state[1]), index)
        image, classes, boxes, _ = self.augment(index, len(self), self.load_labelled, size, rng, mosaic_on=bool(self.state[0]))
        meta = {"path": str(self.images[index]), "index": index, "letterbox": (1.0, 0.0, 0.0, size, size), "boxes_xyxy": boxes,
                "class_ids": classes}
        return self.to_sample(image, classes, boxes, meta)

    def to_sample(self, image_bgr: np.ndarray, classes: np.ndarray, boxes_xyxy: np.ndarray, meta: dict):
        """(image (3, S, S) uint8 RGB, a view of S x S x 3 pixels; targets (N, 5) cls cx cy w h normalised; meta)."""
        size = self.imgsz
        tensor = torch.from_numpy(cv2.cvtColor(image_bgr, cv2.COLOR_BGR2RGB)).permute(2, 0, 1)
        boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
        xywh = np.stack(((boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2, boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]), 1) / size
        targets = torch.from_numpy(np.concatenate((np.asarray(classes, np.float64).reshape(-1, 1), xywh), 1)).float()
        return tensor, targets, meta


def collate_detection(samples):
    """Images stacked as (B, S, S, 3) uint8 pixels, handed on as the channels-last (B, 3, S, S) view of them."""
    images = torch.stack([sample[0].permute(1, 2, 0) for sample in samples]).permute(0, 3, 1, 2)
    targets = [torch.cat((torch.full((len(t), 1), float(i)), t), 1) for i, (_, t, _) in enumerate(samples)]
    return images, torch.cat(targets) if targets else torch.zeros(0, 6), [sample[2] for sample in samples]


class DetectionDataModule(L.LightningDataModule):
    """YOLO dataset YAML -> train / val / test loaders for the YOLOv8 family.

    Args:
        dataset_yaml: the dataset YAML (``path, train, val, test, names``).
        imgsz: square network input; rounded up to a multiple of 32 with a warning.
        mosaic, random_scale, translate, hsv_h, hsv_s, hsv_v, fliplr, flipud: the training augmentation,
            :class:`vloc_train.data.augment.DetectAugment`'s arguments (``data/markers.yaml`` takes them
            from configs/augment/detect.yaml).
        close_mosaic: mosaic off for the last N epochs (the module calls :meth:`set_epoch`).
        lighting: probability of DetectAugment's changed-visit look (object-loop sets; default 0 = off).
        worker_nice: raise the loader workers' nice value by this much (0: same priority as training). On a
            machine with as many cores as torch threads, a worker at the training threads' priority takes a core
            from them mid-step; niced, it runs in the gaps where the step is single-threaded.
        cache: keep the resized training images in RAM (decoded once at setup; shared by forked workers).
        cache_max_bytes: the cache's budget; images past it are decoded on use (see the module docstring for sizes).
        validate: run ``vloc_train.data.validate`` first and refuse data that fails it.
        max_images: use only the first N images of each split (quick runs and tests).
        generate_if_missing / generated_dir: render the synthetic world's ``preset`` when the YAML is
            missing, but only when the YAML is ``generated_dir/dataset.yaml``, the synthetic set's own
            file (``data/markers.yaml``: ``datasets/<preset>_<generate_size>``). A YAML you name is never
            rendered; a missing one is an error.
    """

    def __init__(
        self,
        dataset_yaml: str = "datasets/markers/dataset.yaml",
        imgsz: int = 640,
        batch_size: int = 8,
        eval_batch_size: int | None = None,
        num_workers: int = 2,
        worker_nice: int = 0,
        mosaic: float = 1.0,
        close_mosaic: int = 10,
        random_scale: float = 0.5,
        translate: float = 0.1,
        hsv_h: float = 0.015,
        hsv_s: float = 0.7,
        hsv_v: float = 0.4,
        fliplr: float = 0.5,
        flipud: float = 0.0,
        lighting: float = 0.0,
        cache: bool = False,
        cache_max_bytes: int = DEFAULT_CACHE_BYTES,
        validate: bool = True,
        max_images: int | None = None,
        seed: int = 0,
        generate_if_missing: bool = False,
        generated_dir: str | None = None,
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
        augmenter = DetectAugment(
            mosaic=hp.mosaic, random_scale=hp.random_scale, translate=hp.translate, hsv_h=hp.hsv_h, hsv_s=hp.hsv_s, hsv_v=hp.hsv_v,
            fliplr=hp.fliplr, flipud=hp.flipud, fill=PAD_VALUE, lighting=hp.lighting,
        ) if augment else None  # fmt: skip
        return DetectionDataset(images, labels, self.imgsz, augment=augmenter, cache=hp.cache and augment, seed=hp.seed,
                                cache_max_bytes=hp.cache_max_bytes)

    def renders_synthetic_set(self) -> bool:
        """Whether ``dataset_yaml`` is the synthetic set's own file, the only one ever generated."""
        if not self.hparams.generate_if_missing or self.hparams.generated_dir is None:
            return False
        return Path(self.hparams.dataset_yaml).resolve() == (Path(self.hparams.generated_dir) / "dataset.yaml").resolve()

    def prepare_data(self) -> None:
        yaml_path = Path(self.hparams.dataset_yaml)
        if yaml_path.exists() or not self.renders_synthetic_set():
            return
        from vloc_train.data.synth import generate

        log.info("rendering the synthetic %s set into %s", self.hparams.preset, yaml_path.parent)
        generate(self.hparams.preset, yaml_path.parent, seed=self.hparams.generate_seed, size=self.hparams.generate_size)

    def setup(self, stage: str | None = None) -> None:
        if self.datasets:
            return
        yaml_path = Path(self.hparams.dataset_yaml)
        if not yaml_path.exists():
            self.prepare_data()  # setup() alone (vloc-eval, scripts) still renders the synthetic default
        if not yaml_path.exists():
            raise CommandError(f"dataset YAML {yaml_path} not found (a file you name is never generated; "
                               f"`vloc-data generate {self.hparams.preset} --out {yaml_path.parent}` renders the synthetic set there)")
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
        # Evaluation under DDP: each image on exactly one rank (no padding duplicates in the metrics).
        sampler = None if shuffle else evaluation_sampler(self.datasets[split], split)
        return DataLoader(
            self.datasets[split], batch_size=self.hparams.batch_size if shuffle else (self.hparams.eval_batch_size or self.hparams.batch_size),
            shuffle=shuffle, sampler=sampler, num_workers=workers, persistent_workers=workers > 0, collate_fn=collate_detection,
            worker_init_fn=functools.partial(lower_priority, self.hparams.worker_nice) if workers and self.hparams.worker_nice else None,
            multiprocessing_context=worker_context(workers),
            generator=torch.Generator().manual_seed(self.hparams.seed) if shuffle else None, drop_last=False,
        )  # fmt: skip

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", False)

    def test_dataloader(self) -> DataLoader:
        split = "test" if "test" in self.datasets else "val"
        return self._loader(split, False)
