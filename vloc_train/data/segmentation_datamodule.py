"""Segmentation (+ boxes) datasets for the YOLOv5 multi-task family: a Lightning DataModule.

Reads a segmentation dataset YAML (``vloc_train.data.formats.masks``): the synthetic
``segmentation`` preset or CamVid after ``vloc-data convert``. Each sample is the image
stretched to ``image_size`` through :func:`vloc_runtime.segmentation.prepare_segmentation_image`
(the runtime's own preprocessing), its mask resized with nearest neighbour, and, for the
multi-task model, the YOLO boxes of ``labels/<split>/<stem>.txt`` (normalised, so unchanged by
the stretch). ``ignore_index`` pixels pass through untouched for the loss and metrics. Training
samples are augmented at input size, before that conversion, by
:class:`vloc_train.data.augment.SegmentAugment` (flips, brightness/contrast), drawn from
``sample_rng(seed, epoch, index)``.

A batch is a dict: ``image`` (B, 3, H, W) float, ``mask`` (B, H, W) long, ``boxes`` (M, 6) =
(image index in batch, class, cx, cy, w, h), ``path`` (list of str).
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from vloc_runtime.formats import FormatError
from vloc_runtime.segmentation import prepare_segmentation_image

from vloc_train.data.augment import SegmentAugment, sample_rng
from vloc_train.data.distributed import evaluation_sampler
from vloc_train.data.formats.masks import SegmentationDataset, read_mask, read_segmentation_dataset
from vloc_train.data.formats.yolo import label_path_for, read_yolo_labels
from vloc_train.data.loaders import worker_context

log = logging.getLogger(__name__)


def read_colour_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None or image.size == 0:
        raise FormatError(path, "image not found or cannot be decoded")
    return image


def load_sample(dataset: SegmentationDataset, image_path: Path, input_size: tuple[int, int], with_boxes: bool,
                with_masks: bool = True):
    """(image uint8 BGR at input size, mask uint8/uint16 at input size or None, boxes (K, 5) float32).

    Raises FormatError for a mask whose size differs from its image or holds ids outside the class list.
    """
    image = read_colour_image(image_path)
    mask = None
    if with_masks:
        mask_path = dataset.mask_path_for(image_path)
        if not mask_path.is_file():
            raise FormatError(mask_path, f"missing mask for image {image_path.name}")
        mask = read_mask(mask_path)
        if mask.shape[:2] != image.shape[:2]:
            raise FormatError(mask_path, f"mask is {mask.shape[1]}x{mask.shape[0]} but image {image_path.name} is "
                                         f"{image.shape[1]}x{image.shape[0]}")
        values = np.unique(mask)
        bad = values[(values >= dataset.nc) & (values != (dataset.ignore_index if dataset.ignore_index is not None else -1))]
        if bad.size:
            raise FormatError(mask_path, f"mask values {bad[:10].tolist()} outside the class list 0..{dataset.nc - 1}"
                                         f" (ignore_index {dataset.ignore_index}) of {dataset.yaml_path}")
        height, width = input_size
        if mask.shape[:2] != (height, width):
            mask = cv2.resize(mask, (width, height), interpolation=cv2.INTER_NEAREST)
    height, width = input_size
    if image.shape[:2] != (height, width):
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_LINEAR)
    boxes = np.zeros((0, 5), dtype=np.float32)
    if with_boxes:
        label_path = label_path_for(image_path)
        if label_path.is_file():
            boxes = read_yolo_labels(label_path, len(dataset.box_names or []) or None)[:, :5].astype(np.float32)
    return image, mask, boxes


class SegmentationSamples(Dataset):
    """One split. Images are decoded, resized and (optionally) kept in memory once."""

    def __init__(self, dataset: SegmentationDataset, images: list[Path], input_size: tuple[int, int],
                 with_boxes: bool, augment: SegmentAugment | None, seed: int, cache: bool, with_masks: bool = True):
        self.dataset, self.images, self.input_size = dataset, images, input_size
        self.with_boxes, self.augment, self.seed, self.with_masks = with_boxes, augment, seed, with_masks
        self.cache: dict[int, tuple] | None = {} if cache else None
        self.epoch = 0
        self.ignore_index = dataset.ignore_index if dataset.ignore_index is not None else 255

    def __len__(self) -> int:
        return len(self.images)

    def _load(self, index: int):
        if self.cache is not None and index in self.cache:
            return self.cache[index]
        sample = load_sample(self.dataset, self.images[index], self.input_size, self.with_boxes, self.with_masks)
        if self.cache is not None:
            self.cache[index] = sample
        return sample

    def __getitem__(self, index: int) -> dict:
        image, mask, boxes = self._load(index)
        if self.augment is not None:
            image, mask, boxes = self.augment(image, mask, boxes, sample_rng(self.seed, self.epoch, index))
        tensor = torch.from_numpy(prepare_segmentation_image(image, self.input_size))
        mask_tensor = (torch.from_numpy(mask.astype(np.int64)) if mask is not None
                       else torch.full(self.input_size, self.ignore_index, dtype=torch.int64))
        return {"image": tensor, "mask": mask_tensor, "boxes": torch.from_numpy(np.ascontiguousarray(boxes)),
                "path": str(self.images[index]), "index": index}


def collate_segmentation(samples: list[dict]) -> dict:
    boxes = [torch.cat((torch.full((len(s["boxes"]), 1), float(i)), s["boxes"]), dim=1) for i, s in enumerate(samples)]
    return {
        "image": torch.stack([s["image"] for s in samples]),
        "mask": torch.stack([s["mask"] for s in samples]),
        "boxes": torch.cat(boxes, dim=0) if boxes else torch.zeros(0, 6),
        "path": [s["path"] for s in samples],
        "index": torch.tensor([s["index"] for s in samples], dtype=torch.int64),
    }


class SegmentationDataModule(L.LightningDataModule):
    """Train / val / test loaders of a segmentation dataset (masks, and boxes for multi-task).

    Args:
        data_dir: the dataset folder (its ``dataset.yaml`` is read) or the YAML itself.
        image_size: network input [height, width] (multiples of 32).
        with_boxes: also load YOLO boxes (multi-task / detection rows).
        with_masks: load masks (off for detection-only training on a set without masks).
        augment: training augmentation, :class:`vloc_train.data.augment.SegmentAugment`: True for its
            defaults, a dict of its arguments (``data/segmentation.yaml`` passes configs/augment/segment.yaml's),
            False / None for none.
        val_fraction / test_fraction: when the YAML defines only ``train`` (e.g. one CamVid split),
            carve val and test out of it, deterministically from ``split_seed``.
        max_images: cap per split (quick CPU runs); None = all.
        generate_if_missing / generated_dir: render the synthetic ``preset`` when ``data_dir`` has no
            dataset.yaml, but only when ``data_dir`` is ``generated_dir``, the synthetic set's own folder
            (``data/segmentation.yaml``: ``datasets/<preset>_<generate_size>``). A folder you name is never
            rendered into; a missing dataset is an error.
        validate: run ``vloc_train.data.validate`` first and refuse data that fails it.
    """

    def __init__(self, data_dir: str = "datasets/segmentation_small", image_size: list[int] | int = (256, 256),
                 batch_size: int = 8, eval_batch_size: int | None = None, num_workers: int = 0,
                 with_boxes: bool = True, with_masks: bool = True, augment: bool | dict = True, cache_images: bool = True,
                 val_fraction: float = 0.2, test_fraction: float = 0.2, split_seed: int = 0,
                 max_images: int | None = None, generate_if_missing: bool = False, generated_dir: str | None = None,
                 preset: str = "segmentation",
                 generate_seed: int = 0, generate_size: str = "small", validate: bool = True, seed: int = 0):
        super().__init__()
        self.save_hyperparameters()
        size = [image_size, image_size] if isinstance(image_size, int) else list(image_size)
        if len(size) != 2 or any(int(v) % 32 or int(v) < 32 for v in size):
            raise ValueError(f"image_size must be [height, width], multiples of 32 (the network's stride), got {image_size}")
        self.input_size = (int(size[0]), int(size[1]))
        path = Path(data_dir)
        self.yaml_path = path if path.suffix in (".yaml", ".yml") else path / "dataset.yaml"
        self.dataset: SegmentationDataset | None = None
        self.split_images: dict[str, list[Path]] = {}
        self.samples: dict[str, SegmentationSamples] = {}
        self.augmenter = (SegmentAugment(**augment) if isinstance(augment, dict)
                          else SegmentAugment() if augment else None)

    # --------------------------------------------------------------- dataset facts for the model
    def describe(self) -> dict:
        """Class names, box names, palette and ignore index: what the module checks against its checkpoint."""
        dataset = self._read()
        return {"class_names": list(dataset.names), "box_names": list(dataset.box_names or []),
                "palette": [list(c) for c in dataset.palette], "ignore_index": dataset.ignore_index,
                "yaml_path": str(dataset.yaml_path)}

    def _read(self) -> SegmentationDataset:
        if self.dataset is None:
            if not self.yaml_path.is_file():
                self.prepare_data()  # setup() or describe() alone (vloc-eval, scripts) still renders the synthetic default
            if not self.yaml_path.is_file():
                raise FormatError(self.yaml_path, f"dataset YAML not found (a folder you name is never generated; "
                                                  f"`vloc-data generate {self.hparams.preset} --out {self.yaml_path.parent}` "
                                                  f"renders the synthetic set there, `vloc-data convert` converts CamVid)")
            self.dataset = read_segmentation_dataset(self.yaml_path)
        return self.dataset

    def renders_synthetic_set(self) -> bool:
        """Whether ``data_dir`` is the synthetic set's own folder, the only one ever generated into."""
        if not self.hparams.generate_if_missing or self.hparams.generated_dir is None:
            return False
        return self.yaml_path.resolve() == (Path(self.hparams.generated_dir) / "dataset.yaml").resolve()

    def prepare_data(self) -> None:
        if self.yaml_path.is_file() or not self.renders_synthetic_set():
            return
        from vloc_train.data.synth import generate

        log.info("generating the synthetic %r set into %s", self.hparams.preset, self.yaml_path.parent)
        generate(self.hparams.preset, self.yaml_path.parent, seed=self.hparams.generate_seed, size=self.hparams.generate_size)

    def _validate(self) -> None:
        from vloc_train.data.validate import validate

        report = validate(self.yaml_path, progress=False)
        if not report.ok:
            print(report.format_report())
            first = report.problems[0]
            raise FormatError(first.file, f"dataset {self.yaml_path} failed validation "
                                          f"({len(report.problems)} problem(s)): {first.message}", first.line)

    def setup(self, stage: str | None = None) -> None:
        if self.samples:
            return
        dataset = self._read()
        if self.hparams.validate:
            self._validate()
        splits = {name: dataset.images(name) for name in ("train", "val", "test") if name in dataset.splits}
        if "train" not in splits or not splits["train"]:
            raise FormatError(self.yaml_path, "no training images (field train)")
        missing = [name for name in ("val", "test") if not splits.get(name)]
        if missing:
            # carve the missing splits out of train, deterministically
            order = np.random.default_rng(self.hparams.split_seed).permutation(len(splits["train"]))
            pool = [splits["train"][i] for i in order]
            fractions = {"val": self.hparams.val_fraction, "test": self.hparams.test_fraction}
            for name in missing:
                count = max(1, int(round(len(order) * fractions[name])))
                splits[name], pool = pool[:count], pool[count:]
            if not pool:
                raise FormatError(self.yaml_path, f"too few images ({len(order)}) to carve {', '.join(missing)} out of train")
            splits["train"] = sorted(pool)
            splits.update({name: sorted(splits[name]) for name in missing})
        if self.hparams.max_images:
            splits = {name: images[: self.hparams.max_images] for name, images in splits.items()}
        self.split_images = splits
        with_boxes = bool(self.hparams.with_boxes and dataset.box_names)
        if self.hparams.with_boxes and not dataset.box_names:
            log.warning("%s has no box_names: training without boxes", self.yaml_path)
        for name, images in splits.items():
            self.samples[name] = SegmentationSamples(
                dataset, images, self.input_size, with_boxes, augment=self.augmenter if name == "train" else None,
                seed=self.hparams.seed, cache=self.hparams.cache_images, with_masks=self.hparams.with_masks,
            )

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        batch = self.hparams.batch_size if shuffle else (self.hparams.eval_batch_size or self.hparams.batch_size)
        generator = torch.Generator().manual_seed(self.hparams.seed)
        # Evaluation under DDP: each image on exactly one rank, so the summed confusion matrix is exact.
        sampler = None if shuffle else evaluation_sampler(self.samples[split], split)
        return DataLoader(self.samples[split], batch_size=batch, shuffle=shuffle, sampler=sampler,
                          num_workers=self.hparams.num_workers,
                          collate_fn=collate_segmentation, generator=generator,
                          # a lone last training sample breaks BatchNorm on PSPNet's 1x1 pooled map
                          drop_last=shuffle and len(self.samples[split]) % batch == 1,
                          persistent_workers=self.hparams.num_workers > 0,
                          multiprocessing_context=worker_context(self.hparams.num_workers))

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", False)

    def set_epoch(self, epoch: int) -> None:
        """Different augmentation every epoch, still a function of (seed, epoch, index)."""
        if "train" in self.samples:
            self.samples["train"].epoch = epoch
