"""The segmentation datamodule on a tiny hand-made dataset: shapes, boxes, ignore index, clear errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from vloc_runtime.formats import FormatError

from vloc_train.data.formats.masks import write_segmentation_dataset_yaml
from vloc_train.data.segmentation_datamodule import SegmentationDataModule

CLASS_NAMES = ["ground", "square", "disc"]
BOX_NAMES = ["square", "disc"]


def make_dataset(root: Path, counts: dict[str, int] | None = None, size: tuple[int, int] = (64, 96), seed: int = 0) -> Path:
    """Images of a red square and a blue disc on grey noise; masks 0/1/2 with a 255 border; YOLO boxes."""
    rng = np.random.default_rng(seed)
    counts = counts or {"train": 8, "val": 3, "test": 3}
    height, width = size
    for split, count in counts.items():
        for folder in ("images", "masks", "labels"):
            (root / folder / split).mkdir(parents=True, exist_ok=True)
        for index in range(count):
            image = rng.integers(90, 140, size=(height, width, 3)).astype(np.uint8)
            mask = np.zeros((height, width), np.uint8)
            side = int(rng.integers(12, 20))
            x0, y0 = int(rng.integers(2, width // 2 - side)), int(rng.integers(2, height - side - 2))
            image[y0:y0 + side, x0:x0 + side] = (30, 30, 220)
            mask[y0:y0 + side, x0:x0 + side] = 1
            radius = int(rng.integers(6, 10))
            cx, cy = int(rng.integers(width // 2 + radius, width - radius - 1)), int(rng.integers(radius + 1, height - radius - 1))
            cv2.circle(image, (cx, cy), radius, (220, 40, 30), -1)
            cv2.circle(mask, (cx, cy), radius, 2, -1)
            mask[0, :] = 255  # a void row
            name = f"{index:04d}.png"
            cv2.imwrite(str(root / "images" / split / name), image)
            cv2.imwrite(str(root / "masks" / split / name), mask)
            boxes = [(0, (x0 + side / 2) / width, (y0 + side / 2) / height, side / width, side / height),
                     (1, cx / width, cy / height, (2 * radius + 1) / width, (2 * radius + 1) / height)]
            (root / "labels" / split / name.replace(".png", ".txt")).write_text(
                "".join(f"{c} {x:.6f} {y:.6f} {w:.6f} {h:.6f}\n" for c, x, y, w, h in boxes))
    write_segmentation_dataset_yaml(root / "dataset.yaml", CLASS_NAMES, {s: f"images/{s}" for s in counts},
                                    ignore_index=255, palette=[[90, 90, 90], [220, 30, 30], [30, 40, 220]],
                                    extra={"box_names": BOX_NAMES})
    return root


def test_batches_carry_images_masks_boxes(tmp_path: Path) -> None:
    make_dataset(tmp_path)
    datamodule = SegmentationDataModule(str(tmp_path), image_size=[64, 96], batch_size=4, augment=False)
    datamodule.setup("fit")
    batch = next(iter(datamodule.train_dataloader()))
    assert batch["image"].shape == (4, 3, 64, 96) and batch["image"].dtype == torch.float32
    assert batch["mask"].shape == (4, 64, 96) and batch["mask"].dtype == torch.int64
    assert set(torch.unique(batch["mask"]).tolist()) <= {0, 1, 2, 255}
    assert (batch["mask"][:, 0] == 255).all()  # the void row survives as ignore_index
    assert batch["boxes"].shape == (8, 6)
    assert sorted(batch["boxes"][:, 0].tolist()) == [0, 0, 1, 1, 2, 2, 3, 3]
    info = datamodule.describe()
    assert info["class_names"] == CLASS_NAMES and info["box_names"] == BOX_NAMES and info["ignore_index"] == 255


def test_flip_moves_boxes_with_the_mask(tmp_path: Path) -> None:
    make_dataset(tmp_path, {"train": 1, "val": 1, "test": 1})
    datamodule = SegmentationDataModule(str(tmp_path), image_size=[64, 96], batch_size=1, augment=True, seed=3)
    datamodule.setup("fit")
    samples = datamodule.samples["train"]
    for epoch in range(6):
        samples.epoch = epoch
        sample = samples[0]
        for class_id, box in zip(sample["boxes"][:, 0].long().tolist(), sample["boxes"][:, 1:].tolist()):
            cx, cy = int(box[0] * 96), int(box[1] * 64)
            assert int(sample["mask"][cy, cx]) == class_id + 1  # box centre lies on its own class


def test_carves_val_and_test_when_only_train_exists(tmp_path: Path) -> None:
    make_dataset(tmp_path, {"train": 10})
    datamodule = SegmentationDataModule(str(tmp_path), image_size=[64, 96], val_fraction=0.2, test_fraction=0.3)
    datamodule.setup("fit")
    sizes = {name: len(images) for name, images in datamodule.split_images.items()}
    assert sizes == {"train": 5, "val": 2, "test": 3}
    assert not set(datamodule.split_images["train"]) & set(datamodule.split_images["test"])


def test_mask_of_wrong_size_is_refused(tmp_path: Path) -> None:
    make_dataset(tmp_path)
    cv2.imwrite(str(tmp_path / "masks" / "train" / "0002.png"), np.zeros((10, 10), np.uint8))
    datamodule = SegmentationDataModule(str(tmp_path), image_size=[64, 96])
    with pytest.raises(FormatError, match=r"0002.png.*mask is 10x10 but image 0002.png is 96x64"):
        datamodule.setup("fit")
    unvalidated = SegmentationDataModule(str(tmp_path), image_size=[64, 96], validate=False)
    unvalidated.setup("fit")
    with pytest.raises(FormatError, match="mask is 10x10 but image 0002.png is 96x64"):
        unvalidated.samples["train"][2]


def test_mask_values_outside_class_list_are_refused(tmp_path: Path) -> None:
    make_dataset(tmp_path)
    cv2.imwrite(str(tmp_path / "masks" / "val" / "0001.png"), np.full((64, 96), 7, np.uint8))
    with pytest.raises(FormatError, match=r"0001.png.*mask values \[7\] outside the class list"):
        SegmentationDataModule(str(tmp_path), image_size=[64, 96]).setup("fit")
    unvalidated = SegmentationDataModule(str(tmp_path), image_size=[64, 96], validate=False)
    unvalidated.setup("fit")
    with pytest.raises(FormatError, match=r"mask values \[7\] outside the class list 0..2"):
        unvalidated.samples["val"][1]


def test_missing_dataset_and_bad_size_are_explained(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="dataset YAML not found"):
        SegmentationDataModule(str(tmp_path / "nothing")).setup("fit")
    with pytest.raises(ValueError, match="multiples of 32"):
        SegmentationDataModule(str(tmp_path), image_size=[60, 96])


# Training samples of the toy set pinned when the augmentation moved from this datamodule into
# vloc_train.data.augment.SegmentAugment (sha256 of image, mask and boxes, first 16 hex digits):
# every reported result was trained on exactly these; re-pin only on purpose.
PINNED = {
    (3, True, 0, 0): "d7a0901e1c96bf88",  # (seed, with_masks, epoch, index)
    (3, True, 1, 4): "690138e2b8656060",
    (1, False, 0, 2): "d50f7e3b373e548b",
}


def test_training_samples_are_the_pinned_ones(tmp_path: Path) -> None:
    import hashlib

    make_dataset(tmp_path)
    for (seed, with_masks, epoch, index), expected in PINNED.items():
        datamodule = SegmentationDataModule(str(tmp_path), image_size=[64, 96], validate=False, seed=seed, with_masks=with_masks)
        datamodule.setup("fit")
        datamodule.set_epoch(epoch)
        sample = datamodule.samples["train"][index]
        digest = hashlib.sha256()
        for key in ("image", "mask", "boxes"):
            digest.update(sample[key].numpy().tobytes())
        assert digest.hexdigest()[:16] == expected, (seed, with_masks, epoch, index)


def test_training_samples_are_segment_augment_of_the_loaded_ones(tmp_path: Path) -> None:
    from vloc_runtime.segmentation import prepare_segmentation_image

    from vloc_train.data.augment import SegmentAugment, sample_rng

    make_dataset(tmp_path)
    settings = {"fliplr": 0.3, "flipud": 0.7, "contrast": [0.5, 1.5], "brightness": [-40.0, 10.0]}
    augmented = SegmentationDataModule(str(tmp_path), image_size=[64, 96], validate=False, seed=2, augment=settings)
    plain = SegmentationDataModule(str(tmp_path), image_size=[64, 96], validate=False, seed=2, augment=False)
    augmented.setup("fit")
    plain.setup("fit")
    augment = SegmentAugment(**settings)
    for epoch, index in ((0, 0), (2, 5), (7, 3)):
        augmented.set_epoch(epoch)
        image, mask, boxes = plain.samples["train"]._load(index)
        image, mask, boxes = augment(image, mask, boxes, sample_rng(2, epoch, index))
        sample = augmented.samples["train"][index]
        assert torch.equal(sample["image"], torch.from_numpy(prepare_segmentation_image(image, (64, 96))))
        assert torch.equal(sample["mask"], torch.from_numpy(mask.astype(np.int64)))
        assert torch.equal(sample["boxes"], torch.from_numpy(boxes))
