"""Training augmentation for the three tasks, configurable from Hydra (``configs/augment/``).

- :class:`PairAugment` (place-recognition pairs, seed 000): random resized crop and
  Gaussian blur, plus colour jitter; each image of a pair gets its own draw.
- :class:`DetectAugment` (YOLO boxes and pose keypoints): HSV shifts (albumentations) and
  one random affine (scale, translation, rotation, shear, flips) applied to the image,
  the boxes and the keypoints with the same matrix. The geometry is done here with
  ``cv2.warpAffine`` rather than by albumentations because albumentations maps keypoints
  with mixed pixel conventions (``W - 1 - x`` for flips, ``x * s`` for scaling), which
  shifts marker corners by up to half a pixel relative to the warped image; PnP
  positioning is trained on those corners. :func:`mosaic` is the four-image mosaic.
- :class:`SegmentAugment`: random scale-crop, flips and colour jitter (albumentations);
  masks (and depth) use nearest-neighbour interpolation so class ids stay class ids.

Labels are YOLO rows ``cls cx cy w h [x y v]*K`` normalised to [0, 1]; internally
coordinates are continuous pixels with the origin at the image's top-left corner.
Every augmenter draws from its own generator: seeded with ``seed`` (plus the DataLoader
worker id) or, without a seed, from ``torch.initial_seed()``, which Lightning's
``seed_everything(workers=True)`` makes distinct per worker and reproducible.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

# albumentations otherwise looks for a newer release on the network at import time.
os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")

import albumentations as A  # noqa: E402
import cv2  # noqa: E402
import numpy as np  # noqa: E402


def _generator(seed: int | None) -> np.random.Generator:
    try:
        import torch

        info = torch.utils.data.get_worker_info()
        worker = info.id if info is not None else 0
        base = seed if seed is not None else torch.initial_seed()
    except ImportError:  # numpy-only use
        worker, base = 0, seed if seed is not None else 0
    return np.random.default_rng([int(base) % (2**63), worker])


def _pair(value: float | Sequence[float]) -> tuple[float, float]:
    return (
        (float(value[0]), float(value[1]))
        if isinstance(value, (list, tuple))
        else (float(value), float(value))
    )


class _Seeded:
    seed: int | None = None
    _rng: np.random.Generator | None = None
    _pipelines: tuple[A.Compose, ...] = ()

    @property
    def rng(self) -> np.random.Generator:
        if self._rng is None:
            self._rng = _generator(self.seed)
            for pipeline in self._pipelines:
                pipeline.set_random_seed(int(self._rng.integers(2**31)))
        return self._rng

    def reseed(self, seed: int) -> None:
        """Restart the random stream (e.g. per epoch or per worker)."""
        self.seed, self._rng = seed, None


# --------------------------------------------------------------------------- pairs
class PairAugment(_Seeded):
    """Random resized crop to ``size`` + Gaussian blur + colour jitter, per image of a pair.

    Args:
        size: output [height, width].
        crop_scale: area fraction of the crop (seed 000 uses random crops).
        crop_ratio: aspect-ratio range of the crop.
        blur_p / blur_sigma: probability and sigma range of the Gaussian blur.
        jitter_p, brightness, contrast, saturation, hue: colour jitter (torchvision semantics).
    """

    def __init__(
        self,
        size: Sequence[int] = (224, 224),
        crop_scale: Sequence[float] = (0.7, 1.0),
        crop_ratio: Sequence[float] = (0.9, 1.1),
        blur_p: float = 0.5,
        blur_sigma: Sequence[float] = (0.1, 1.5),
        jitter_p: float = 0.8,
        brightness: float = 0.3,
        contrast: float = 0.3,
        saturation: float = 0.3,
        hue: float = 0.03,
        seed: int | None = None,
    ) -> None:
        self.size = (int(size[0]), int(size[1]))
        self.seed = seed
        self.pipeline = A.Compose(
            [
                A.RandomResizedCrop(size=self.size, scale=_pair(crop_scale), ratio=_pair(crop_ratio), p=1.0),
                A.GaussianBlur(blur_limit=0, sigma_limit=_pair(blur_sigma), p=blur_p),
                A.ColorJitter(
                    brightness=brightness, contrast=contrast, saturation=saturation, hue=hue, p=jitter_p
                ),
            ]
        )
        self._pipelines = (self.pipeline,)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        _ = self.rng
        return self.pipeline(image=image)["image"]

    def pair(self, image_a: np.ndarray, image_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self(image_a), self(image_b)


# --------------------------------------------------------------------------- detection
def yolo_to_pixels(
    labels: np.ndarray, width: int, height: int, kpt_shape: Sequence[int] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(classes (N,), boxes (N, 4) as x0 y0 x1 y1 px, keypoints (N, K, D) px) from YOLO rows."""
    count, dim = (int(kpt_shape[0]), int(kpt_shape[1])) if kpt_shape else (0, 2)
    labels = np.asarray(labels, dtype=np.float64).reshape(len(labels), 5 + count * dim)
    classes = labels[:, 0].copy()
    cx, cy, w, h = (labels[:, 1] * width, labels[:, 2] * height, labels[:, 3] * width, labels[:, 4] * height)
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    keypoints = labels[:, 5 : 5 + count * dim].reshape(len(labels), count, dim).copy()
    keypoints[..., 0] *= width
    keypoints[..., 1] *= height
    return classes, boxes, keypoints


def pixels_to_yolo(
    classes: np.ndarray, boxes: np.ndarray, keypoints: np.ndarray, width: int, height: int
) -> np.ndarray:
    """Inverse of :func:`yolo_to_pixels` (float32 rows)."""
    cx = (boxes[:, 0] + boxes[:, 2]) / 2 / width
    cy = (boxes[:, 1] + boxes[:, 3]) / 2 / height
    w = (boxes[:, 2] - boxes[:, 0]) / width
    h = (boxes[:, 3] - boxes[:, 1]) / height
    points = keypoints.copy()
    if points.size:
        points[..., 0] /= width
        points[..., 1] /= height
    rows = np.concatenate(
        [
            np.stack([classes, cx, cy, w, h], axis=1),
            points.reshape(len(classes), points.shape[1] * points.shape[2]),
        ],
        axis=1,
    )
    return rows.astype(np.float32)


def filter_and_clip(
    classes: np.ndarray,
    boxes: np.ndarray,
    keypoints: np.ndarray,
    width: int,
    height: int,
    min_visibility: float,
    min_size: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Clip boxes to the image, drop those mostly outside or tiny, un-label keypoints outside.

    A keypoint outside the image gets visibility 0 and coordinates (0, 0), as the YOLO
    pose format expects; without a visibility column it is clipped to the border.
    """
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    clipped = boxes.copy()
    clipped[:, [0, 2]] = clipped[:, [0, 2]].clip(0, width)
    clipped[:, [1, 3]] = clipped[:, [1, 3]].clip(0, height)
    clipped_w, clipped_h = clipped[:, 2] - clipped[:, 0], clipped[:, 3] - clipped[:, 1]
    keep = (
        (clipped_w >= min_size)
        & (clipped_h >= min_size)
        & (clipped_w * clipped_h >= min_visibility * np.maximum(area, 1e-12))
    )
    classes, clipped, keypoints = classes[keep], clipped[keep], keypoints[keep].copy()
    if keypoints.size:
        inside = (
            (keypoints[..., 0] >= 0)
            & (keypoints[..., 0] <= width)
            & (keypoints[..., 1] >= 0)
            & (keypoints[..., 1] <= height)
        )
        if keypoints.shape[-1] == 3:
            keypoints[..., 2] = np.where(inside, keypoints[..., 2], 0.0)
            keypoints[keypoints[..., 2] == 0, :2] = 0.0
        else:
            keypoints[..., 0] = keypoints[..., 0].clip(0, width)
            keypoints[..., 1] = keypoints[..., 1].clip(0, height)
    return classes, clipped, keypoints


def _apply_affine(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    return points @ matrix[:2, :2].T + matrix[:2, 2]


def warp_labels(
    classes: np.ndarray,
    boxes: np.ndarray,
    keypoints: np.ndarray,
    matrix: np.ndarray,
    flip_idx: Sequence[int] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes (as the extent of their warped corners) and keypoints through a continuous-pixel affine."""
    corners = np.stack([boxes[:, [0, 1]], boxes[:, [2, 1]], boxes[:, [2, 3]], boxes[:, [0, 3]]], axis=1)
    warped = _apply_affine(corners.reshape(-1, 2), matrix).reshape(-1, 4, 2)
    new_boxes = (
        np.concatenate([warped.min(axis=1), warped.max(axis=1)], axis=1) if len(boxes) else boxes.copy()
    )
    new_keypoints = keypoints.copy()
    if keypoints.size:
        new_keypoints[..., :2] = _apply_affine(keypoints[..., :2].reshape(-1, 2), matrix).reshape(
            keypoints.shape[:-1] + (2,)
        )
        if flip_idx is not None and np.linalg.det(matrix[:2, :2]) < 0:
            new_keypoints = new_keypoints[:, list(flip_idx)]
    return classes, new_boxes, new_keypoints


def warp_image(
    image: np.ndarray,
    matrix: np.ndarray,
    size: tuple[int, int],
    fill: int | float,
    interpolation: int = cv2.INTER_LINEAR,
) -> np.ndarray:
    """Warp with a matrix given in continuous pixel coordinates (origin at the top-left corner).

    OpenCV addresses pixel centres (pixel i sits at continuous i + 0.5), hence the shifts.
    """
    shift = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    unshift = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])
    full = np.vstack([matrix[:2], [0.0, 0.0, 1.0]])
    pixel_matrix = unshift @ full @ shift
    border = (fill,) * (image.shape[2] if image.ndim == 3 else 1)
    return cv2.warpAffine(
        image,
        pixel_matrix[:2],
        (size[1], size[0]),
        flags=interpolation,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=border,
    )


class DetectAugment(_Seeded):
    """HSV + random affine (+ flips) for YOLO boxes and keypoints, transformed consistently.

    Args:
        hue_shift / sat_shift / val_shift: albumentations HueSaturationValue limits (hue in
            OpenCV's 0..180 units for uint8 images, saturation and value on 0..255); hsv_p its probability.
        degrees, translate, scale, shear: affine ranges (rotation +-degrees, translation as a
            fraction of the size, scale gain 1 +- scale, shear +-degrees), as in YOLO training.
        fliplr / flipud: flip probabilities. Markers are chiral (a mirrored marker is not a
            marker), so these default to 0; enable them for object sets.
        flip_idx: keypoint permutation applied when the warp mirrors (sets with left/right keypoints).
        min_visibility: keep a box when at least this fraction of it stays in the image.
        min_size: minimum box side in pixels after augmentation.
        fill: grey level of the border uncovered by the warp.
        blur_p: probability of a light Gaussian blur (sigma 0.1..1.0).
    """

    def __init__(
        self,
        hue_shift: float = 3.0,
        sat_shift: float = 40.0,
        val_shift: float = 30.0,
        hsv_p: float = 0.8,
        degrees: float = 0.0,
        translate: float = 0.1,
        scale: float = 0.5,
        shear: float = 0.0,
        fliplr: float = 0.0,
        flipud: float = 0.0,
        flip_idx: Sequence[int] | None = None,
        min_visibility: float = 0.35,
        min_size: float = 2.0,
        fill: int = 114,
        blur_p: float = 0.0,
        seed: int | None = None,
    ) -> None:
        self.degrees, self.translate, self.scale, self.shear = (
            float(degrees),
            float(translate),
            float(scale),
            float(shear),
        )
        self.fliplr, self.flipud = float(fliplr), float(flipud)
        self.flip_idx = list(flip_idx) if flip_idx is not None else None
        self.min_visibility, self.min_size, self.fill = float(min_visibility), float(min_size), fill
        self.seed = seed
        self.photometric = A.Compose(
            [
                A.HueSaturationValue(
                    hue_shift_limit=hue_shift, sat_shift_limit=sat_shift, val_shift_limit=val_shift, p=hsv_p
                ),
                A.GaussianBlur(blur_limit=0, sigma_limit=(0.1, 1.0), p=blur_p),
            ]
        )
        self._pipelines = (self.photometric,)

    def random_matrix(self, width: int, height: int) -> np.ndarray:
        """A 3x3 affine in continuous pixels: centre, flip, rotate + scale, shear, translate back."""
        rng = self.rng
        centre = np.array([[1, 0, -width / 2], [0, 1, -height / 2], [0, 0, 1]], dtype=np.float64)
        flip = np.diag(
            [-1.0 if rng.random() < self.fliplr else 1.0, -1.0 if rng.random() < self.flipud else 1.0, 1.0]
        )
        angle = math.radians(rng.uniform(-self.degrees, self.degrees))
        gain = rng.uniform(1 - self.scale, 1 + self.scale)
        rotation = np.array(
            [
                [gain * math.cos(angle), -gain * math.sin(angle), 0],
                [gain * math.sin(angle), gain * math.cos(angle), 0],
                [0, 0, 1],
            ]
        )
        shear = np.eye(3)
        shear[0, 1] = math.tan(math.radians(rng.uniform(-self.shear, self.shear)))
        shear[1, 0] = math.tan(math.radians(rng.uniform(-self.shear, self.shear)))
        back = np.eye(3)
        back[0, 2] = width / 2 + rng.uniform(-self.translate, self.translate) * width
        back[1, 2] = height / 2 + rng.uniform(-self.translate, self.translate) * height
        return back @ shear @ rotation @ flip @ centre

    def __call__(
        self, image: np.ndarray, labels: np.ndarray, kpt_shape: Sequence[int] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Augment one image (H, W, 3 uint8, RGB) and its YOLO rows; returns the same layout."""
        height, width = image.shape[:2]
        matrix = self.random_matrix(width, height)
        image = self.photometric(image=image)["image"]
        image = warp_image(image, matrix, (height, width), self.fill)
        classes, boxes, keypoints = yolo_to_pixels(labels, width, height, kpt_shape)
        classes, boxes, keypoints = warp_labels(classes, boxes, keypoints, matrix, self.flip_idx)
        classes, boxes, keypoints = filter_and_clip(
            classes, boxes, keypoints, width, height, self.min_visibility, self.min_size
        )
        return image, pixels_to_yolo(classes, boxes, keypoints, width, height)


def mosaic(
    images: Sequence[np.ndarray],
    labels: Sequence[np.ndarray],
    size: int,
    rng: np.random.Generator,
    kpt_shape: Sequence[int] | None = None,
    fill: int = 114,
    min_visibility: float = 0.35,
    min_size: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Four images around a random centre in one ``size`` x ``size`` picture (YOLO mosaic).

    Each image is resized so its longer side is ``size`` and placed in one quadrant
    touching the centre, which is drawn uniformly from the middle half of the output.
    """
    if len(images) != 4 or len(labels) != 4:
        raise ValueError(f"mosaic takes 4 images and 4 label arrays, got {len(images)} and {len(labels)}")
    channels = images[0].shape[2] if images[0].ndim == 3 else 1
    canvas = np.full(
        (size, size, channels) if images[0].ndim == 3 else (size, size), fill, dtype=images[0].dtype
    )
    centre_x, centre_y = (int(rng.uniform(0.25 * size, 0.75 * size)) for _ in range(2))
    all_classes, all_boxes, all_keypoints = [], [], []
    for quadrant, (image, rows) in enumerate(zip(images, labels)):
        height, width = image.shape[:2]
        ratio = size / max(height, width)
        new_w, new_h = max(1, round(width * ratio)), max(1, round(height * ratio))
        resized = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
        # Top-left corner of the resized image on the canvas, per quadrant (TL, TR, BL, BR).
        left = centre_x - new_w if quadrant in (0, 2) else centre_x
        top = centre_y - new_h if quadrant in (0, 1) else centre_y
        x0, y0, x1, y1 = max(left, 0), max(top, 0), min(left + new_w, size), min(top + new_h, size)
        if x1 > x0 and y1 > y0:
            canvas[y0:y1, x0:x1] = resized[y0 - top : y1 - top, x0 - left : x1 - left]
        classes, boxes, keypoints = yolo_to_pixels(rows, width, height, kpt_shape)
        # cv2.resize maps continuous coordinates exactly by the scale factor (new / old size).
        matrix = np.array([[new_w / width, 0, left], [0, new_h / height, top], [0, 0, 1]], dtype=np.float64)
        classes, boxes, keypoints = warp_labels(classes, boxes, keypoints, matrix)
        # Boxes of this image may be cut by its own quadrant's border, not only the canvas.
        limits = np.array([x0, y0, x1, y1], dtype=np.float64)
        keep_area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
        cut = np.stack(
            [
                boxes[:, 0].clip(x0, x1),
                boxes[:, 1].clip(y0, y1),
                boxes[:, 2].clip(x0, x1),
                boxes[:, 3].clip(y0, y1),
            ],
            axis=1,
        )
        cut_w, cut_h = cut[:, 2] - cut[:, 0], cut[:, 3] - cut[:, 1]
        keep = (
            (cut_w >= min_size)
            & (cut_h >= min_size)
            & (cut_w * cut_h >= min_visibility * np.maximum(keep_area, 1e-12))
        )
        if keypoints.size:
            outside = (
                (keypoints[..., 0] < limits[0])
                | (keypoints[..., 0] > limits[2])
                | (keypoints[..., 1] < limits[1])
                | (keypoints[..., 1] > limits[3])
            )
            if keypoints.shape[-1] == 3:
                keypoints[..., 2] = np.where(outside, 0.0, keypoints[..., 2])
                keypoints[keypoints[..., 2] == 0, :2] = 0.0
        all_classes.append(classes[keep])
        all_boxes.append(cut[keep])
        all_keypoints.append(keypoints[keep])
    classes = np.concatenate(all_classes)
    boxes = np.concatenate(all_boxes).reshape(-1, 4)
    count, dim = (int(kpt_shape[0]), int(kpt_shape[1])) if kpt_shape else (0, 2)
    keypoints = np.concatenate(all_keypoints).reshape(len(classes), count, dim)
    return canvas, pixels_to_yolo(classes, boxes, keypoints, size, size)


# --------------------------------------------------------------------------- segmentation
class SegmentAugment(_Seeded):
    """Random scale-crop to ``size``, flips and colour jitter; masks and depth stay exact ids.

    Args:
        size: output [height, width].
        crop_scale: area fraction of the crop before resizing (small = zoom in).
        crop_ratio: aspect-ratio range of the crop.
        fliplr / flipud: flip probabilities (nadir aerial views have no preferred "up").
        jitter_p, brightness, contrast, saturation, hue: colour jitter on the image only.
        box_min_visibility: keep a box (multi-task sets) while this fraction of it stays in the crop.
    """

    def __init__(
        self,
        size: Sequence[int] = (256, 256),
        crop_scale: Sequence[float] = (0.25, 1.0),
        crop_ratio: Sequence[float] = (0.75, 1.333),
        fliplr: float = 0.5,
        flipud: float = 0.5,
        jitter_p: float = 0.8,
        brightness: float = 0.3,
        contrast: float = 0.3,
        saturation: float = 0.3,
        hue: float = 0.02,
        box_min_visibility: float = 0.35,
        seed: int | None = None,
    ) -> None:
        self.size = (int(size[0]), int(size[1]))
        self.seed = seed
        self.pipeline = A.Compose(
            [
                A.RandomResizedCrop(
                    size=self.size,
                    scale=_pair(crop_scale),
                    ratio=_pair(crop_ratio),
                    mask_interpolation=cv2.INTER_NEAREST,
                    p=1.0,
                ),
                A.HorizontalFlip(p=fliplr),
                A.VerticalFlip(p=flipud),
                A.ColorJitter(
                    brightness=brightness, contrast=contrast, saturation=saturation, hue=hue, p=jitter_p
                ),
            ],
            additional_targets={"depth": "mask"},
            mask_interpolation=cv2.INTER_NEAREST,
            # Boxes of multi-task sets are normalised, so crops and flips map them exactly.
            bbox_params=A.BboxParams(
                format="yolo", label_fields=["box_classes"], min_visibility=box_min_visibility, clip=True
            ),
        )
        self._pipelines = (self.pipeline,)

    def __call__(
        self,
        image: np.ndarray,
        mask: np.ndarray,
        depth: np.ndarray | None = None,
        boxes: np.ndarray | None = None,
    ) -> dict[str, Any]:
        """{"image", "mask"[, "depth"][, "boxes"]} augmented together; ``boxes`` are YOLO rows (N, 5)."""
        _ = self.rng
        inputs: dict[str, Any] = {"image": image, "mask": mask}
        if depth is not None:
            inputs["depth"] = depth
        rows = (
            np.zeros((0, 5), np.float32)
            if boxes is None
            else np.asarray(boxes, np.float32).reshape(len(boxes), 5)
        )
        result = self.pipeline(**inputs, bboxes=rows[:, 1:5], box_classes=rows[:, 0].tolist())
        output = {key: result[key] for key in inputs}
        if boxes is not None:
            kept = np.asarray(result["bboxes"], dtype=np.float32).reshape(-1, 4)
            classes = np.asarray(result["box_classes"], dtype=np.float32).reshape(-1, 1)
            output["boxes"] = np.concatenate([classes, kept], axis=1)
        return output


def build_augment(config: Any) -> Any:
    """An augmenter from a Hydra config (``_target_`` + args), a plain dict of the same, or None."""
    if config is None or callable(config):
        return config
    from hydra.utils import instantiate

    return instantiate(config, _convert_="all")
