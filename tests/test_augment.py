"""Augmentation: boxes and keypoints follow the warped image, masks keep their class ids."""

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
    mosaic,
    warp_image,
    warp_labels,
    yolo_to_pixels,
)
from vloc_train.data.formats.yolo import parse_yolo_labels, write_yolo_labels

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "augment"
WIDTH, HEIGHT = 160, 120


def marker_rows(boxes_px: list[tuple[float, float, float, float]]) -> np.ndarray:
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
    return np.asarray(rows, dtype=np.float32)


def bright_extent(image: np.ndarray) -> tuple[float, float, float, float]:
    """Continuous-pixel extent of the pixels brighter than half (pixel i spans [i, i + 1])."""
    ys, xs = np.nonzero(image[..., 0] > 127)
    return xs.min(), ys.min(), xs.max() + 1, ys.max() + 1


def test_detect_boxes_follow_the_image_content() -> None:
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    image[30:60, 40:80] = 255
    labels = marker_rows([(40, 30, 80, 60)])
    augment = DetectAugment(hsv_p=0.0, translate=0.2, scale=0.4, fliplr=0.5, flipud=0.5, seed=3)
    checked = 0
    for _ in range(20):
        out, rows = augment(image, labels, (5, 3))
        if not len(rows) or rows[0, 1] - rows[0, 3] / 2 < 0.01 or rows[0, 1] + rows[0, 3] / 2 > 0.99:
            continue  # clipped boxes are compared in the mosaic test
        if rows[0, 2] - rows[0, 4] / 2 < 0.01 or rows[0, 2] + rows[0, 4] / 2 > 0.99:
            continue
        box = (rows[0, 1:5] * [WIDTH, HEIGHT, WIDTH, HEIGHT]).astype(np.float64)
        expected = np.array(
            [box[0] - box[2] / 2, box[1] - box[3] / 2, box[0] + box[2] / 2, box[1] + box[3] / 2]
        )
        np.testing.assert_allclose(bright_extent(out), expected, atol=1.0)
        checked += 1
    assert checked >= 8


@pytest.mark.parametrize("flip", [(1, 1), (-1, 1), (1, -1)])
def test_keypoints_land_on_their_pixels(flip: tuple[int, int]) -> None:
    """Each keypoint marks a blob; after the warp the blob's centroid is where the keypoint went."""
    labels = marker_rows([(50.5, 35.25, 90.75, 70.5)])
    classes, boxes, keypoints = yolo_to_pixels(labels, WIDTH, HEIGHT, (5, 3))
    angle = np.radians(17)
    linear = 1.3 * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]) @ np.diag(flip)
    matrix = np.eye(3)
    matrix[:2, :2] = linear
    matrix[:2, 2] = (
        np.array([WIDTH / 2, HEIGHT / 2]) - linear @ np.array([WIDTH / 2, HEIGHT / 2]) + [6.0, -4.0]
    )
    _, _, warped_keypoints = warp_labels(classes, boxes, keypoints, matrix)
    ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH] + 0.5  # pixel centres in continuous coordinates
    for (kx, ky, _), (wx, wy, _) in zip(keypoints[0], warped_keypoints[0]):
        blob = np.exp(-((xs - kx) ** 2 + (ys - ky) ** 2) / (2 * 2.0**2))
        warped = warp_image((blob * 1000).astype(np.float32), matrix, (HEIGHT, WIDTH), 0)
        centroid = (np.sum(warped * xs) / warped.sum(), np.sum(warped * ys) / warped.sum())
        assert centroid == pytest.approx((wx, wy), abs=0.1)


def test_detect_output_is_always_valid_yolo(tmp_path: Path) -> None:
    labels = marker_rows([(2, 2, 40, 30), (120, 90, 158, 118), (60, 40, 100, 80)])
    augment = DetectAugment(
        degrees=20,
        translate=0.3,
        scale=0.6,
        shear=5,
        fliplr=0.5,
        flipud=0.5,
        flip_idx=[1, 0, 3, 2, 4],
        seed=0,
    )
    image = np.random.default_rng(0).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    saw_unlabelled = False
    for index in range(30):
        out, rows = augment(image, labels, (5, 3))
        assert out.shape == image.shape and rows.shape[1] == 20
        write_yolo_labels(tmp_path / f"{index}.txt", rows)
        _, problems = parse_yolo_labels(tmp_path / f"{index}.txt", 1, (5, 3))
        assert problems == [], [str(p) for p in problems]
        saw_unlabelled |= bool((rows[:, 7::3] == 0).any())
    assert saw_unlabelled  # some corners left the image and were marked v = 0


def test_images_without_objects() -> None:
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    empty = np.zeros((0, 20), np.float32)
    out, rows = DetectAugment(seed=0)(image, empty, (5, 3))
    assert out.shape == image.shape and rows.shape == (0, 20)
    canvas, rows = mosaic(
        [image] * 4,
        [empty, marker_rows([(40, 30, 80, 60)]), empty, empty],
        128,
        np.random.default_rng(0),
        (5, 3),
    )
    assert canvas.shape == (128, 128, 3) and rows.shape[1] == 20
    boxes_only = [np.array([[0, 0.5, 0.5, 0.4, 0.4]], np.float32)] * 4
    canvas, rows = mosaic([image] * 4, boxes_only, 128, np.random.default_rng(0))
    assert rows.shape[1] == 5 and len(rows) >= 1
    _, rows = DetectAugment(seed=0)(image, boxes_only[0])
    assert rows.shape == (1, 5)


def test_detect_is_deterministic_from_seed() -> None:
    image = np.random.default_rng(1).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    labels = marker_rows([(40, 30, 80, 60)])
    first = DetectAugment(degrees=10, fliplr=0.5, seed=7)
    second = DetectAugment(degrees=10, fliplr=0.5, seed=7)
    for _ in range(3):
        (a, la), (b, lb) = first(image, labels, (5, 3)), second(image, labels, (5, 3))
        assert np.array_equal(a, b) and np.array_equal(la, lb)


def test_mosaic_boxes_match_content() -> None:
    images, labels = [], []
    for index in range(4):
        image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
        x0, y0 = 20 + 10 * index, 15 + 5 * index
        image[y0 : y0 + 40, x0 : x0 + 50] = 255
        images.append(image)
        labels.append(marker_rows([(x0, y0, x0 + 50, y0 + 40)]))
    canvas, rows = mosaic(images, labels, 200, np.random.default_rng(5), kpt_shape=(5, 3))
    assert canvas.shape == (200, 200, 3) and 1 <= len(rows) <= 4
    for row in rows:
        cx, cy, w, h = row[1:5] * 200
        x0, y0, x1, y1 = (
            int(np.floor(cx - w / 2)),
            int(np.floor(cy - h / 2)),
            int(np.ceil(cx + w / 2)),
            int(np.ceil(cy + h / 2)),
        )
        inside = canvas[max(y0 + 1, 0) : y1 - 1, max(x0 + 1, 0) : x1 - 1, 0]
        assert inside.size and inside.min() > 200  # the box covers bright pixels only
        ring = canvas[max(y0 - 2, 0) : y1 + 2, max(x0 - 2, 0) : x1 + 2, 0]
        assert (ring > 127).sum() <= (w + 2) * (h + 2)  # and all of them


def test_segmentation_masks_keep_class_ids_and_alignment() -> None:
    rng = np.random.default_rng(0)
    mask = np.kron(rng.integers(0, 4, (12, 16)), np.ones((10, 10), dtype=np.int64)).astype(np.uint8)
    mask[mask == 3] = 255  # the ignore index
    palette = np.array(
        [[255, 0, 0], [0, 255, 0], [0, 0, 255]] + [[0, 0, 0]] * 252 + [[255, 255, 255]], np.uint8
    )
    image = palette[mask]
    depth = (mask.astype(np.uint16) * 1000 + 7).astype(np.uint16)
    augment = SegmentAugment(size=(64, 96), jitter_p=0.0, seed=1)
    for _ in range(10):
        out = augment(image, mask, depth)
        assert (
            out["image"].shape == (64, 96, 3)
            and out["mask"].shape == (64, 96)
            and out["mask"].dtype == np.uint8
        )
        assert set(np.unique(out["mask"])) <= {0, 1, 2, 255}
        assert set(np.unique(out["depth"])) <= {7, 1007, 2007, 255007 % 65536}
        agree = np.mean(np.all(palette[out["mask"]] == out["image"], axis=-1))
        assert agree > 0.8  # image (linear) and mask (nearest) differ only along class borders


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
    assert build_augment(None) is None


def test_segmentation_boxes_follow_the_crop() -> None:
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    image[30:60, 40:80] = 255
    mask = np.zeros((HEIGHT, WIDTH), np.uint8)
    mask[30:60, 40:80] = 1
    boxes = np.array([[3, 60 / WIDTH, 45 / HEIGHT, 40 / WIDTH, 30 / HEIGHT]], np.float32)
    augment = SegmentAugment(size=(96, 128), crop_scale=(0.6, 1.0), jitter_p=0.0, seed=2)
    checked = 0
    for _ in range(10):
        out = augment(image, mask, boxes=boxes)
        if len(out["boxes"]) == 0:
            continue
        cls, cx, cy, w, h = out["boxes"][0]
        x0, y0, x1, y1 = (cx - w / 2) * 128, (cy - h / 2) * 96, (cx + w / 2) * 128, (cy + h / 2) * 96
        ys, xs = np.nonzero(out["mask"] == 1)
        assert cls == 3
        np.testing.assert_allclose(
            [x0, y0, x1, y1], [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], atol=1.0
        )
        checked += 1
    assert checked >= 5
    assert "boxes" not in augment(image, mask)
