"""Augmentation: boxes and keypoints follow the augmented image, masks keep their class ids."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from vloc_train.data.augment import (
    DetectAugment,
    PairAugment,
    SegmentAugment,
    build_augment,
    sample_rng,
    yolo_keypoints,
)

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "augment"
WIDTH, HEIGHT = 160, 120  # the images given to DetectAugment are already resized to S = 160
SIZE = 160


def marker_rows(boxes_px: list[tuple[float, float, float, float]]) -> np.ndarray:
    """YOLO pose rows: the box and 5 keypoints (4 corners clockwise from top-left, centre), v = 2."""
    rows = []
    for x0, y0, x1, y1 in boxes_px:
        corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1), ((x0 + x1) / 2, (y0 + y1) / 2)]
        rows.append(
            [
                0,
                (x0 + x1) / 2 / WIDTH,
                (y0 + y1) / 2 / HEIGHT,
                (x1 - x0) / WIDTH,
                (y1 - y0) / HEIGHT,
                *[v for x, y in corners for v in (x / WIDTH, y / HEIGHT, 2)],
            ]
        )
    return np.asarray(rows, dtype=np.float32).reshape(-1, 20)


def loader(images: list[np.ndarray], labels: list[np.ndarray]):
    return lambda index: (images[index], labels[index])


def bright_extent(image: np.ndarray) -> tuple[float, float, float, float]:
    """Continuous-pixel extent of the pixels brighter than half (pixel i spans [i, i + 1])."""
    ys, xs = np.nonzero(image[..., 0] > 127)
    return xs.min(), ys.min(), xs.max() + 1, ys.max() + 1


@pytest.mark.parametrize("mosaic", [0.0, 1.0])
def test_detect_boxes_follow_the_image_content(mosaic: float) -> None:
    """One bright rectangle (in each of the mosaic's four copies): every box output covers one, to 1 px."""
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    image[30:60, 40:80] = 255
    augment = DetectAugment(mosaic=mosaic, hsv_h=0, hsv_s=0, hsv_v=0, translate=0.2, random_scale=0.4, fliplr=0.5, flipud=0.5, fill=0)
    checked = 0
    for index in range(20):
        out, _, boxes, _ = augment(0, 1, loader([image], [marker_rows([(40, 30, 80, 60)])]), SIZE, sample_rng(3, 0, index))
        labels = np.zeros(out.shape[:2], np.int32)
        for box in boxes:
            if box.min() < 1 or box.max() > SIZE - 1:
                continue  # clipped by the border: the content is cut as well, but the rounding differs
            x0, y0, x1, y1 = np.floor(box - 2).clip(0, SIZE).astype(int)
            labels[:] = 0
            labels[y0 : y1 + 4, x0 : x1 + 4] = 1
            np.testing.assert_allclose(bright_extent(out * labels[..., None].astype(np.uint8)), box, atol=1.0)
            checked += 1
    assert checked >= 10


@pytest.mark.parametrize("mosaic", [0.0, 1.0])
@pytest.mark.parametrize("flips", [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)])
def test_keypoints_land_on_their_pixels(mosaic: float, flips: tuple[float, float]) -> None:
    """Each keypoint marks a blob; after augmentation the blob's centroid is where the keypoint went."""
    labels = marker_rows([(50.5, 35.25, 90.75, 70.5)])
    points = yolo_keypoints(labels, WIDTH, HEIGHT, (5, 3))[0]
    ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH] + 0.5  # pixel centres in continuous coordinates
    augment = DetectAugment(mosaic=mosaic, hsv_h=0, hsv_s=0, hsv_v=0, fliplr=flips[0], flipud=flips[1], fill=0)
    out_ys, out_xs = np.mgrid[0:SIZE, 0:SIZE] + 0.5
    checked = 0
    for k, (kx, ky, _) in enumerate(points):
        blob = 255 * np.exp(-((xs - kx) ** 2 + (ys - ky) ** 2) / (2 * 2.5**2))
        image = np.repeat(blob.round().astype(np.uint8)[..., None], 3, axis=2)  # grey: HSV is exact on it
        for draw in range(4):
            out, _, _, keypoints = augment(0, 1, loader([image], [labels]), SIZE, sample_rng(k, draw, 0), kpt_shape=(5, 3))
            for wx, wy, visible in keypoints[:, k]:
                if not visible or min(wx, wy) < 12 or max(wx, wy) > SIZE - 12:
                    continue
                window = (np.abs(out_xs - wx) < 10) & (np.abs(out_ys - wy) < 10)
                weight = out[..., 0] * window
                centroid = (np.sum(weight * out_xs) / weight.sum(), np.sum(weight * out_ys) / weight.sum())
                assert centroid == pytest.approx((wx, wy), abs=0.1)
                checked += 1
    assert checked >= 8


def test_flip_idx_swaps_left_and_right_keypoints() -> None:
    labels = marker_rows([(40, 30, 80, 60)])
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    plain = DetectAugment(mosaic=0, fliplr=1.0)
    swapped = DetectAugment(mosaic=0, fliplr=1.0, flip_idx=[1, 0, 3, 2, 4])
    _, _, _, a = plain(0, 1, loader([image], [labels]), SIZE, sample_rng(0, 0, 0), kpt_shape=(5, 3))
    _, _, _, b = swapped(0, 1, loader([image], [labels]), SIZE, sample_rng(0, 0, 0), kpt_shape=(5, 3))
    np.testing.assert_array_equal(b[0], a[0][[1, 0, 3, 2, 4]])
    assert a[0, 0, 0] > a[0, 1, 0]  # mirrored: the top-left corner went right


def test_detect_output_is_always_valid() -> None:
    """Boxes inside the picture with positive size; keypoints visible inside it or (0, 0, 0)."""
    labels = marker_rows([(2, 2, 40, 30), (120, 90, 158, 118), (60, 40, 100, 80)])
    image = np.random.default_rng(0).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    augment = DetectAugment(mosaic=0.5, random_scale=0.6, translate=0.3, fliplr=0.5, flipud=0.5)
    saw_unlabelled = saw_dropped = False
    for index in range(30):
        out, classes, boxes, points = augment(index % 2, 2, loader([image] * 2, [labels] * 2), SIZE, sample_rng(0, 0, index), kpt_shape=(5, 3))
        assert out.shape == (SIZE, SIZE, 3) and out.dtype == np.uint8 and out.flags.c_contiguous
        assert classes.dtype == np.int64 and boxes.shape == (len(classes), 4) and points.shape == (len(classes), 5, 3)
        assert (boxes >= 0).all() and (boxes <= SIZE).all() and (boxes[:, 2:] - boxes[:, :2] > 2).all()
        visible = points[..., 2] > 0
        assert ((points[..., :2] >= 0) & (points[..., :2] <= SIZE)).all()
        assert (points[~visible] == 0).all()
        saw_unlabelled |= bool((~visible).any())
        saw_dropped |= len(classes) % 3 != 0  # 3 boxes per image, 1 or 4 images
    assert saw_unlabelled  # some corners left the image and were marked v = 0
    assert saw_dropped  # and some boxes were cut to slivers


def test_images_without_objects() -> None:
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    empty = np.zeros((0, 20), np.float32)
    for mosaic in (0.0, 1.0):
        out, classes, boxes, points = DetectAugment(mosaic=mosaic)(0, 1, loader([image], [empty]), SIZE, sample_rng(0, 0, 0), kpt_shape=(5, 3))
        assert out.shape == (SIZE, SIZE, 3) and classes.shape == (0,) and boxes.shape == (0, 4) and points.shape == (0, 5, 3)
    boxes_only = [np.array([[0, 0.5, 0.5, 0.4, 0.4]], np.float32)] * 4
    _, classes, boxes, points = DetectAugment()(0, 4, loader([image] * 4, boxes_only), SIZE, sample_rng(0, 0, 1))
    assert len(classes) >= 1 and boxes.shape == (len(classes), 4) and points is None


def test_detect_is_a_function_of_the_generator() -> None:
    images = [np.random.default_rng(i).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8) for i in range(3)]
    labels = [marker_rows([(40, 30, 80, 60)])] * 3
    augment = DetectAugment(fliplr=0.5, flipud=0.5)
    for index in range(3):
        a = augment(index, 3, loader(images, labels), SIZE, sample_rng(7, 1, index), kpt_shape=(5, 3))
        b = augment(index, 3, loader(images, labels), SIZE, sample_rng(7, 1, index), kpt_shape=(5, 3))
        assert all(np.array_equal(x, y) for x, y in zip(a, b))
    other = augment(0, 3, loader(images, labels), SIZE, sample_rng(7, 2, 0))
    assert not np.array_equal(other[0], augment(0, 3, loader(images, labels), SIZE, sample_rng(7, 1, 0))[0])


def test_keypoints_do_not_change_the_boxes() -> None:
    """Carrying keypoints draws nothing more: the image and boxes are those of a boxes-only call."""
    images = [np.random.default_rng(i).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8) for i in range(4)]
    labels = [marker_rows([(40, 30, 80, 60), (100, 70, 150, 110)])] * 4
    augment = DetectAugment(fliplr=0.5, flipud=0.5)
    for index in range(8):
        with_points = augment(index % 4, 4, loader(images, labels), SIZE, sample_rng(1, 0, index), kpt_shape=(5, 3))
        boxes_only = augment(index % 4, 4, loader(images, [rows[:, :5] for rows in labels]), SIZE, sample_rng(1, 0, index))
        for x, y in zip(with_points[:3], boxes_only[:3]):
            assert np.array_equal(x, y)


def test_segmentation_masks_keep_class_ids_and_boxes_follow_the_flips() -> None:
    rng = np.random.default_rng(0)
    mask = np.kron(rng.integers(0, 4, (12, 16)), np.ones((10, 10), dtype=np.int64)).astype(np.uint8)
    mask[mask == 3] = 255  # the ignore index
    mask[30:60, 40:80] = 1
    palette = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]] + [[0, 0, 0]] * 252 + [[255, 255, 255]], np.uint8)
    image = palette[mask]
    boxes = np.array([[1, 60 / WIDTH, 45 / HEIGHT, 40 / WIDTH, 30 / HEIGHT]], np.float32)
    still = SegmentAugment(contrast=(1.0, 1.0), brightness=(0.0, 0.0))
    flipped = set()
    for index in range(12):
        out_image, out_mask, out_boxes = still(image, mask, boxes, sample_rng(0, 0, index))
        assert out_image.shape == image.shape and out_mask.dtype == np.uint8 and out_boxes.dtype == np.float32
        assert set(np.unique(out_mask)) <= {0, 1, 2, 255}
        assert np.array_equal(palette[out_mask], out_image)  # image and mask stay aligned
        cls, cx, cy, w, h = out_boxes[0]
        assert cls == 1 and int(out_mask[int(cy * HEIGHT), int(cx * WIDTH)]) == 1  # the box sits on its class
        flipped.add(not np.array_equal(out_mask, mask))
    assert flipped == {True, False}
    grey = np.full_like(image, 128)
    jittered, _, _ = SegmentAugment()(grey, mask, boxes, sample_rng(0, 0, 1))
    assert jittered.dtype == np.uint8 and len(np.unique(jittered)) == 1 and jittered[0, 0, 0] != 128
    assert SegmentAugment()(image, None, np.zeros((0, 5), np.float32), sample_rng(0, 0, 0))[1] is None


def test_pair_augment_shape_and_independent_draws() -> None:
    image = np.random.default_rng(2).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    augment = PairAugment(size=(96, 96), seed=0)
    a, b = augment.pair(image, image)
    assert a.shape == b.shape == (96, 96, 3) and not np.array_equal(a, b)
    again = PairAugment(size=(96, 96), seed=0).pair(image, image)
    assert np.array_equal(again[0], a) and np.array_equal(again[1], b)


@pytest.mark.parametrize("name", ["pairs", "detect", "segment"])
def test_hydra_configs_instantiate(name: str) -> None:
    config = OmegaConf.load(CONFIGS / f"{name}.yaml")
    augment = build_augment(config)
    expected = {"pairs": PairAugment, "detect": DetectAugment, "segment": SegmentAugment}[name]
    assert isinstance(augment, expected)
    if name == "detect":  # the markers set's values: no flips (markers are chiral)
        assert (augment.mosaic, augment.random_scale, augment.hsv, augment.fliplr) == (1.0, 0.5, (0.015, 0.7, 0.4), 0.0)
    assert build_augment(None) is None
