"""Detection datamodule and module: batches, augmentation, and the clear errors the issue asks for."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from detection_toy import make_toy_yolo_dataset
from vloc_runtime.formats import FormatError
from vloc_runtime.subcommands import CommandError

from vloc_train.data.detection_datamodule import DetectionDataModule, round_image_size
from vloc_train.lit.base import check_checkpoint_task
from vloc_train.lit.detect import DetectionModule


@pytest.fixture()
def toy(tmp_path):
    return make_toy_yolo_dataset(tmp_path / "toy", {"train": 8, "val": 3, "test": 3})


def test_eval_batches_are_letterboxed_with_boxes_in_original_pixels(toy):
    datamodule = DetectionDataModule(str(toy), imgsz=128, batch_size=4, num_workers=0)
    datamodule.setup("fit")
    images, targets, metas = next(iter(datamodule.val_dataloader()))
    # uint8 pixels, a channels-last view (the module makes the floats)
    assert images.shape == (3, 3, 128, 128) and images.dtype == torch.uint8 and images.is_contiguous(memory_format=torch.channels_last)
    assert targets.shape[1] == 6 and set(targets[:, 0].long().tolist()) <= {0, 1, 2}
    # 96 x 128 image -> scale 1, 16 px of padding top and bottom
    scale, pad_x, pad_y, height, width = metas[0]["letterbox"]
    assert (scale, pad_x, pad_y, height, width) == (1.0, 0.0, 16.0, 96, 128)
    first = targets[targets[:, 0] == 0][:, 2:].numpy() * 128
    boxes = metas[0]["boxes_xyxy"]
    np.testing.assert_allclose(first[:, 0] - first[:, 2] / 2, boxes[:, 0], atol=1e-3)
    np.testing.assert_allclose(first[:, 1] - first[:, 3] / 2, boxes[:, 1] + 16, atol=1e-3)
    # the letterbox's padding is grey 114 (pixel rows 0..15)
    assert torch.equal(images[0, :, :16], torch.full_like(images[0, :, :16], 114))
    module = DetectionModule(num_classes=3, imgsz=128)
    floats = module.network_input(images)
    assert floats.dtype == torch.float32 and floats.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(floats, images.float() / 255)
    # the RGB order of the pixels in the file (OpenCV reads BGR)
    import cv2

    assert torch.equal(images[0, :, 16:-16].permute(1, 2, 0), torch.from_numpy(cv2.imread(metas[0]["path"])[:, :, ::-1].copy()))


def test_training_batches_are_augmented_deterministically_and_mosaic_closes(toy):
    datamodule = DetectionDataModule(str(toy), imgsz=128, batch_size=4, num_workers=0, close_mosaic=1)
    datamodule.setup("fit")
    dataset = datamodule.datasets["train"]
    first, second = dataset[0], dataset[0]
    assert torch.equal(first[0], second[0]) and torch.equal(first[1], second[1])  # same epoch + index = same sample
    targets = first[1]
    assert len(targets) and (targets[:, 1:] >= 0).all() and (targets[:, 1:] <= 1).all()
    datamodule.set_epoch(9, 10)  # last epoch: mosaic off
    assert int(dataset.state[0]) == 0
    datamodule.set_epoch(0, 10)
    assert int(dataset.state[0]) == 1


def test_image_size_is_rounded_up_to_the_stride_with_a_warning(caplog):
    with caplog.at_level(logging.WARNING):
        assert round_image_size(300) == 320
    assert "multiple of the largest stride" in caplog.text
    assert round_image_size(320) == 320
    assert DetectionModule(num_classes=3, imgsz=300).hparams.imgsz == 320


def test_class_id_beyond_nc_is_refused_naming_file_and_line(toy):
    label = toy.parent / "labels" / "train" / "0003.txt"
    label.write_text(label.read_text() + "7 0.5 0.5 0.1 0.1\n")
    datamodule = DetectionDataModule(str(toy), imgsz=128, num_workers=0)
    with pytest.raises(FormatError) as error:
        datamodule.setup("fit")
    assert "0003.txt" in str(error.value) and "class id 7" in str(error.value)


def test_empty_split_is_refused(tmp_path):
    yaml_path = make_toy_yolo_dataset(tmp_path / "toy", {"train": 2, "val": 0})
    with pytest.raises((CommandError, FormatError), match="no images|empty|val"):
        DetectionDataModule(str(yaml_path), imgsz=128, num_workers=0, validate=False).setup("fit")


def test_missing_dataset_says_how_to_make_it(tmp_path):
    with pytest.raises(CommandError, match="vloc-data generate markers"):
        DetectionDataModule(str(tmp_path / "nothing" / "dataset.yaml"), num_workers=0).setup("fit")


def test_model_and_dataset_class_counts_must_agree(toy):
    import lightning as L

    datamodule = DetectionDataModule(str(toy), imgsz=128, batch_size=4, num_workers=0)
    module = DetectionModule(num_classes=13, imgsz=128)
    trainer = L.Trainer(max_epochs=1, accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False)
    with pytest.raises(CommandError, match="3 classes but model.num_classes is 13"):
        trainer.fit(module, datamodule=datamodule)


def test_checkpoint_of_another_task_is_refused():
    with pytest.raises(CommandError, match="task 'siamese'"):
        check_checkpoint_task({"vloc_task": "siamese"}, DetectionModule.task, "x.ckpt")


def test_optimizer_groups_keep_weight_decay_off_bn_and_biases():
    module = DetectionModule(num_classes=3, imgsz=128)
    optimizer = module.configure_optimizers()
    groups = {group["group"]: group for group in optimizer.param_groups}
    assert groups["weights"]["weight_decay"] == 5e-4 and groups["bn"]["weight_decay"] == 0 and groups["bias"]["weight_decay"] == 0
    counted = sum(p.numel() for group in optimizer.param_groups for p in group["params"])
    assert counted == sum(p.numel() for p in module.parameters() if p.requires_grad)
    assert all(p.ndim == 1 for p in groups["bias"]["params"]) and optimizer.defaults["nesterov"]


def test_adamw_option_keeps_the_groups_and_warms_beta1_like_momentum():
    module = DetectionModule(num_classes=3, imgsz=128, optimizer="adamw", lr0=0.001, momentum=0.9, warmup_momentum=0.8)
    optimizer = module.configure_optimizers()
    assert isinstance(optimizer, torch.optim.AdamW)
    assert [group["group"] for group in optimizer.param_groups] == ["weights", "bn", "bias"]
    assert optimizer.param_groups[0]["betas"] == (0.9, 0.999) and optimizer.param_groups[1]["weight_decay"] == 0
    with pytest.raises(CommandError, match="model.optimizer must be 'sgd' or 'adamw'"):
        DetectionModule(num_classes=3, imgsz=128, optimizer="lion")


def test_one_fit_epoch_with_warmup_schedule_and_metrics(toy, tmp_path):
    import lightning as L

    datamodule = DetectionDataModule(str(toy), imgsz=64, batch_size=4, num_workers=0, close_mosaic=0)
    module = DetectionModule(num_classes=3, imgsz=64, structure="trim", head="gdetect", box_loss="wiou_v3", warmup_epochs=1.0)
    trainer = L.Trainer(max_epochs=2, accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0)
    trainer.fit(module, datamodule=datamodule)
    groups = {group["group"]: group for group in trainer.optimizers[0].param_groups}
    # second epoch (after the 2-step warmup): lr = lr0 * lf(1) = 0.01 * ((1 - 1/2) * 0.99 + 0.01)
    assert groups["weights"]["lr"] == pytest.approx(0.01 * (0.5 * 0.99 + 0.01))
    assert groups["bias"]["momentum"] == pytest.approx(0.937)
    assert set(module.final_metrics["val"]) >= {"precision", "recall", "map50", "map50_95"}
    assert module.criterion.box_loss.momentum < 0.5  # the paper's momentum from batches x epochs
    assert module.hparams.class_names == ["red", "green", "blue"]
    paths = module.save_plots("val", tmp_path / "plots")
    assert {p.name for p in paths} == {"val_pr_curve.png", "val_f1_curve.png", "val_confusion_matrix.png"}


def test_ram_cache_gives_the_same_samples(toy):
    cached = DetectionDataModule(str(toy), imgsz=128, num_workers=0, cache=True, validate=False)
    plain = DetectionDataModule(str(toy), imgsz=128, num_workers=0, cache=False, validate=False)
    cached.setup("fit")
    plain.setup("fit")
    assert all(image is not None for image in cached.datasets["train"].cache)
    assert plain.datasets["train"].cache == [None] * 8
    for index in (0, 5):
        a, b = cached.datasets["train"][index], plain.datasets["train"][index]
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_ram_cache_stops_at_its_byte_budget(toy):
    one_image = 96 * 128 * 3  # the toy images are 96 x 128, already imgsz on the long side
    datamodule = DetectionDataModule(str(toy), imgsz=128, num_workers=0, cache=True, cache_max_bytes=3 * one_image + 1, validate=False)
    datamodule.setup("fit")
    dataset = datamodule.datasets["train"]
    assert [image is not None for image in dataset.cache] == [True] * 3 + [False] * 5
    plain = DetectionDataModule(str(toy), imgsz=128, num_workers=0, validate=False)
    plain.setup("fit")
    for index in (1, 6):  # one cached, one decoded on use
        assert torch.equal(dataset[index][0], plain.datasets["train"][index][0])


# Training samples of the toy set pinned when the augmentation moved from this datamodule into
# vloc_train.data.augment.DetectAugment (sha256 of the image tensor, targets and the meta's boxes
# and class ids, first 16 hex digits): every reported result was trained on exactly these. If one changes, the training
# samples changed; re-pin only on purpose. Keys: (settings, mosaic on, epoch, index).
STRONG = dict(mosaic=0.5, fliplr=0.5, flipud=0.5, random_scale=0.9, translate=0.3, hsv_h=0.1, hsv_s=0.9, hsv_v=0.9, seed=5)
PINNED = {
    ("default", True, 0, 0): "04374811ab3e5d5a",
    ("default", True, 1, 3): "64da22af775e5893",
    ("default", False, 0, 5): "f9bc2ea7e54e1a71",
    ("strong", True, 0, 1): "c2f478dd8340de95",
    ("strong", True, 1, 6): "2a17368ab929f2f1",
    ("strong", False, 1, 2): "46005b119a9fb9d0",
}


def _digest(*arrays) -> str:
    import hashlib

    digest = hashlib.sha256()
    for array in arrays:
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()[:16]


def test_training_samples_are_the_pinned_ones(toy):
    for settings, kwargs in (("default", {}), ("strong", STRONG)):
        datamodule = DetectionDataModule(str(toy), imgsz=128, num_workers=0, validate=False, **kwargs)
        datamodule.setup("fit")
        dataset = datamodule.datasets["train"]
        for (name, mosaic_on, epoch, index), expected in PINNED.items():
            if name == settings:
                dataset.set_epoch(epoch, mosaic_on)
                image, targets, meta = dataset[index]
                assert meta["boxes_xyxy"].dtype == np.float64 and meta["class_ids"].dtype == np.int64
                # pinned on the float 0-1 images the loader made before it shipped uint8: the same pixels
                assert image.dtype == torch.uint8
                assert _digest(image.float() / 255, targets, meta["boxes_xyxy"], meta["class_ids"]) == expected, (name, mosaic_on, epoch, index)


def test_training_samples_are_detect_augment_of_the_resized_images(toy):
    """The datamodule's sample is DetectAugment, with the datamodule's arguments, on the images
    resized to imgsz, drawn from sample_rng(seed, epoch, index)."""
    import cv2

    from vloc_train.data.augment import DetectAugment, sample_rng
    from vloc_train.data.formats.yolo import read_yolo_dataset

    datamodule = DetectionDataModule(str(toy), imgsz=128, num_workers=0, validate=False, **STRONG)
    datamodule.setup("fit")
    dataset = datamodule.datasets["train"]
    yolo = read_yolo_dataset(toy)
    paths = yolo.images("train")
    images = [cv2.imread(str(path)) for path in paths]  # 96 x 128: the longer side is already imgsz
    labels = [yolo.labels(path) for path in paths]
    augment = DetectAugment(**{key: STRONG[key] for key in STRONG if key != "seed"})
    for mosaic_on, epoch, index in ((True, 0, 0), (True, 3, 4), (False, 1, 7)):
        dataset.set_epoch(epoch, mosaic_on)
        image, targets, meta = dataset[index]
        out, classes, boxes, _ = augment(index, len(paths), lambda i: (images[i], labels[i]), 128, sample_rng(5, epoch, index), mosaic_on)
        assert torch.equal(image, torch.from_numpy(out[:, :, ::-1].transpose(2, 0, 1).copy()))
        assert np.array_equal(meta["boxes_xyxy"], boxes) and np.array_equal(meta["class_ids"], classes)
        assert np.array_equal(targets[:, 0].numpy(), classes.astype(np.float32))


class _NiceOfWorker(torch.utils.data.Dataset):
    """Each item is the nice value of the process that produced it."""

    def __len__(self) -> int:
        return 2

    def __getitem__(self, index: int) -> int:
        import os

        return os.nice(0)


def test_niced_loader_workers_give_the_same_batches_at_a_lower_priority(toy):
    import os

    niced = DetectionDataModule(str(toy), imgsz=128, batch_size=4, num_workers=1, worker_nice=5, validate=False)
    plain = DetectionDataModule(str(toy), imgsz=128, batch_size=4, num_workers=0, validate=False)
    for datamodule in (niced, plain):
        datamodule.setup("fit")
    loader = niced.train_dataloader()
    for (images, targets, _), (expected_images, expected_targets, _) in zip(loader, plain.train_dataloader()):
        assert torch.equal(images, expected_images) and torch.equal(targets, expected_targets)
    # the worker runs niced; the training process keeps its priority
    probe = torch.utils.data.DataLoader(_NiceOfWorker(), num_workers=1, worker_init_fn=loader.worker_init_fn)
    assert [int(value) for value in probe] == [min(os.nice(0) + 5, 19)] * 2
    assert plain.train_dataloader().worker_init_fn is None
