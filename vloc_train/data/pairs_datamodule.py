"""Place-recognition pairs for the Siamese family: a Lightning DataModule over pairs CSVs.

Layout (DESIGN.md): ``DIR/train.csv``, ``DIR/val.csv`` (optional: a deterministic 80/20
split of train.csv is used when it is absent), ``DIR/test.csv`` (optional), with
``image_a,image_b,label`` rows (1 = same place, paths relative to the CSV).

Images go through :func:`vloc_runtime.embedding.prepare_image`, the very function the
runtime uses, so training and deployment see identical tensors. Training pairs get the
paper's augmentation through :class:`vloc_train.data.augment.PairAugment`: a random
resized crop and a Gaussian blur (motion-blur stand-in), optionally colour jitter.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from vloc_runtime.embedding import prepare_image
from vloc_runtime.formats import FormatError

from vloc_train.data.augment import PairAugment
from vloc_train.data.loaders import worker_context

log = logging.getLogger(__name__)


def read_image(path: Path) -> np.ndarray:
    """BGR uint8 image; FormatError naming the file when it is missing or cannot be decoded."""
    if not path.is_file():
        raise FormatError(path, "image not found")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None or image.size == 0:
        raise FormatError(path, "cannot decode image (corrupt or not an image)")
    return image


class PairDataset(Dataset):
    """(image_a, image_b, label) tensors: RGB float in [0, 1], (3, H, W); label 1.0 = same place."""

    def __init__(
        self,
        records: list,
        input_size: tuple[int, int],
        augmentation: PairAugment | None = None,
        cache: dict[Path, np.ndarray] | None = None,
    ):
        self.records = records
        self.input_size = input_size
        self.augmentation = augmentation
        self.cache = cache

    def __len__(self) -> int:
        return len(self.records)

    def _load(self, path: Path) -> np.ndarray:
        if self.cache is not None and path in self.cache:
            return self.cache[path]
        return read_image(path)

    def _tensor(self, image: np.ndarray) -> torch.Tensor:
        if self.augmentation is not None:
            # PairAugment crops and resizes to the input size; prepare_image then only converts.
            image = self.augmentation(image)
        return torch.from_numpy(prepare_image(image, self.input_size))

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        record = self.records[index]
        return {
            "image_a": self._tensor(self._load(record.image_a)),
            "image_b": self._tensor(self._load(record.image_b)),
            "label": torch.tensor(float(record.label)),
            "index": torch.tensor(index),
        }


def split_records(records: list, val_fraction: float, seed: int) -> tuple[list, list]:
    """Deterministic shuffle-and-cut: the same records and seed always give the same split."""
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    order = np.random.default_rng(seed).permutation(len(records))
    cut = int(round(len(records) * (1.0 - val_fraction)))
    return [records[i] for i in order[:cut]], [records[i] for i in order[cut:]]


class PairDataModule(L.LightningDataModule):
    """Train / val / test pair loaders from a pairs dataset folder.

    Args:
        data_dir: the dataset folder holding the CSVs.
        image_size: network input [height, width].
        batch_size: pairs per batch (the paper: 11).
        augment: random resized crop + Gaussian blur on training pairs (the paper's);
            ``color_jitter_probability`` > 0 adds colour jitter (not in the paper).
        val_fraction / split_seed: the 80/20 split used when ``val_csv`` is absent.
        generate_if_missing / generated_dir: render the synthetic ``preset`` when train.csv is
            missing, but only when ``data_dir`` is ``generated_dir``, the synthetic set's own
            folder (``datasets/<preset>_<size>``). A folder the user named is never rendered
            into: a missing one is an error.
        cache_images: decode each image once and keep it in memory (small sets; speeds CPU training).
        validate: run ``vloc_train.data.validate`` first and refuse data that fails it.
    """

    def __init__(
        self,
        data_dir: str = "datasets/pairs_small",
        train_csv: str = "train.csv",
        val_csv: str | None = "val.csv",
        test_csv: str | None = "test.csv",
        image_size: list[int] | int = 224,
        batch_size: int = 11,
        eval_batch_size: int | None = None,
        num_workers: int = 0,
        augment: bool = True,
        crop_scale: list[float] = (0.7, 1.0),
        blur_probability: float = 0.5,
        blur_sigma: list[float] = (0.1, 1.5),
        color_jitter_probability: float = 0.0,
        augment_seed: int | None = None,
        val_fraction: float = 0.2,
        split_seed: int = 0,
        generate_if_missing: bool = False,
        generated_dir: str | None = None,
        preset: str = "pairs",
        generate_seed: int = 0,
        generate_size: str = "small",
        cache_images: bool = False,
        validate: bool = True,
        max_pairs: int | None = None,
    ):
        super().__init__()
        self.save_hyperparameters()
        self.data_dir = Path(data_dir)
        size = [image_size, image_size] if isinstance(image_size, int) else list(image_size)
        if len(size) != 2 or min(size) < 16:
            raise ValueError(
                f"image_size must be one int or [height, width] of at least 16 px, got {image_size}"
            )
        self.input_size = (int(size[0]), int(size[1]))
        # Without augment_seed the augmenter draws from torch.initial_seed(), which
        # seed_everything(workers=True) makes reproducible and distinct per worker.
        self.augmentation = (
            PairAugment(
                size=self.input_size,
                crop_scale=tuple(crop_scale),
                blur_p=blur_probability,
                blur_sigma=tuple(blur_sigma),
                jitter_p=color_jitter_probability,
                seed=augment_seed,
            )
            if augment
            else None
        )
        self.records: dict[str, list] = {}
        self._cache: dict[Path, np.ndarray] | None = None

    # ------------------------------------------------------------------ preparation
    def renders_synthetic_set(self) -> bool:
        """Whether ``data_dir`` is the synthetic set's own folder, the only one ever generated into."""
        if not self.hparams.generate_if_missing or self.hparams.generated_dir is None:
            return False
        return self.data_dir.resolve() == Path(self.hparams.generated_dir).resolve()

    def prepare_data(self) -> None:
        if (self.data_dir / self.hparams.train_csv).is_file() or not self.renders_synthetic_set():
            return
        from vloc_train.data.synth import generate

        log.info("generating the synthetic %r set into %s", self.hparams.preset, self.data_dir)
        generate(
            self.hparams.preset,
            self.data_dir,
            seed=self.hparams.generate_seed,
            size=self.hparams.generate_size,
        )

    def _validate(self) -> bool:
        """Run the shared validator; True when it ran and passed (it has then decoded every image)."""
        try:
            from vloc_train.data.validate import validate
        except ImportError:  # the validator is optional at import time only
            log.warning("vloc_train.data.validate is not available; skipping dataset validation")
            return False
        report = validate(self.data_dir)
        if not report.ok:
            print(report.format_report(max_lines=20))
            first = report.problems[0]
            raise FormatError(
                first.file,
                f"{first.message} (dataset {self.data_dir} failed validation with {len(report.problems)} error(s))",
                first.line,
            )
        return True

    def _read(self, name: str | None, required: bool) -> list | None:
        from vloc_train.data.formats.pairs import read_pairs_csv

        if name is None:
            return None
        path = self.data_dir / name
        if not path.is_file():
            if required:
                raise FormatError(path, "pair file not found (expected a CSV image_a,image_b,label)")
            return None
        records = read_pairs_csv(path)
        return records[: self.hparams.max_pairs] if self.hparams.max_pairs else records

    def setup(self, stage: str | None = None) -> None:
        if self.records:
            return
        if not self.data_dir.is_dir():
            hint = f"vloc-data generate {self.hparams.preset} --out {self.data_dir} renders the synthetic set there"
            raise FormatError(self.data_dir, f"dataset folder not found (a folder you name is never generated; {hint})")
        validated = self._validate() if self.hparams.validate else False
        train = self._read(self.hparams.train_csv, required=True)
        val = self._read(self.hparams.val_csv, required=False)
        if val is None:
            train, val = split_records(train, self.hparams.val_fraction, self.hparams.split_seed)
        test = self._read(self.hparams.test_csv, required=False)
        self.records = {"train": train, "val": val, "test": test or []}
        if self.hparams.cache_images or not validated:  # the validator has already decoded every image
            self._check_images()

    def _check_images(self) -> None:
        """Decode every image once, so a corrupt file fails here with its name, not inside a worker."""
        paths = sorted(
            {
                path
                for records in self.records.values()
                for record in records
                for path in (record.image_a, record.image_b)
            }
        )
        cache: dict[Path, np.ndarray] = {}
        for path in paths:
            image = read_image(path)
            if self.hparams.cache_images:
                cache[path] = image
        self._cache = cache if self.hparams.cache_images else None

    # ------------------------------------------------------------------ loaders
    def dataset(self, stage: str) -> PairDataset:
        self.setup()
        augmentation = self.augmentation if stage == "train" else None
        return PairDataset(self.records[stage], self.input_size, augmentation, self._cache)

    def _loader(self, stage: str) -> DataLoader:
        dataset = self.dataset(stage)
        train = stage == "train"
        batch_size = (
            self.hparams.batch_size
            if train
            else (self.hparams.eval_batch_size or 4 * self.hparams.batch_size)
        )
        return DataLoader(
            dataset,
            batch_size=batch_size,
            shuffle=train,
            drop_last=train and len(dataset) > batch_size,
            num_workers=self.hparams.num_workers,
            persistent_workers=self.hparams.num_workers > 0,
            multiprocessing_context=worker_context(self.hparams.num_workers),
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train")

    def val_dataloader(self) -> DataLoader:
        return self._loader("val")

    def test_dataloader(self) -> DataLoader:
        if not self.records.get("test"):
            self.setup()
        if not self.records["test"]:
            raise FormatError(
                self.data_dir / (self.hparams.test_csv or "test.csv"),
                "no test pairs (pair file not found or empty)",
            )
        return self._loader("test")
