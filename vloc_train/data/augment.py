"""Training augmentation for the three tasks, configurable from Hydra (``configs/augment/``).

One implementation per task, and the datamodules call it, so what is here is what training does:

- :class:`PairAugment` (place-recognition pairs, seed 000; the pairs datamodule): random
  resized crop and Gaussian blur, plus colour jitter; each image of a pair gets its own draw.
- :class:`DetectAugment` (the detection datamodule, ultralytics-style): mosaic of four images
  on a 2S x 2S canvas, one random scale + translation into S x S that drops boxes cut to
  slivers, HSV gains through lookup tables, flips; pose keypoints can ride along.
- :class:`SegmentAugment` (the segmentation datamodule): flips (masks and YOLO boxes follow)
  and brightness/contrast jitter on the image.

:class:`DetectAugment` and :class:`SegmentAugment` draw everything from the generator they are
given, which the datamodules make with :func:`sample_rng` from (seed, epoch, index), so a sample
is the same whatever the worker, the batch order or a resume. :class:`PairAugment` owns its
stream: seeded with ``seed`` (plus the DataLoader worker id) or, without a seed, from
``torch.initial_seed()``, which Lightning's ``seed_everything(workers=True)`` makes distinct per
worker and reproducible.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

# albumentations otherwise looks for a newer release on the network at import time.
os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")

import albumentations as A  # noqa: E402
import cv2  # noqa: E402
import numpy as np  # noqa: E402
from vloc_runtime.detection import PAD_VALUE  # noqa: E402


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


def source_aspect_crop(
    size: tuple[int, int], crop_scale: tuple[float, float], crop_ratio: tuple[float, float],
    height: int, width: int, seed: int,
) -> A.Compose:
    """A seeded random resized crop to ``size`` whose aspect ratio is ``crop_ratio`` times the source's own width/height."""
    aspect = width / height
    ratio = (crop_ratio[0] * aspect, crop_ratio[1] * aspect)
    crop = A.Compose([A.RandomResizedCrop(size=size, scale=crop_scale, ratio=ratio, p=1.0)])
    crop.set_random_seed(seed)
    return crop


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
        crop_ratio: aspect-ratio range of the crop, as a multiple of the source image's own
            width/height: a crop looks like the whole frame resized to ``size``, which is what
            evaluation and the runtime feed the network (an absolute ratio cropped the middle
            35 px of every 64x32 Nordland frame and stretched it 1.8x wide).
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
        self.crop_scale, self.crop_ratio = _pair(crop_scale), _pair(crop_ratio)
        self._crops: dict[tuple[int, int], A.Compose] = {}  # one per source shape, seeded from the stream
        self.pipeline = A.Compose(
            [
                A.GaussianBlur(blur_limit=0, sigma_limit=_pair(blur_sigma), p=blur_p),
                A.ColorJitter(
                    brightness=brightness, contrast=contrast, saturation=saturation, hue=hue, p=jitter_p
                ),
            ]
        )
        self._pipelines = (self.pipeline,)

    def reseed(self, seed: int) -> None:
        super().reseed(seed)
        self._crops = {}

    def _crop(self, height: int, width: int) -> A.Compose:
        rng = self.rng
        crop = self._crops.get((height, width))
        if crop is None:
            crop = source_aspect_crop(self.size, self.crop_scale, self.crop_ratio, height, width, int(rng.integers(2**31)))
            self._crops[(height, width)] = crop
        return crop

    def __call__(self, image: np.ndarray) -> np.ndarray:
        _ = self.rng
        cropped = self._crop(image.shape[0], image.shape[1])(image=image)["image"]
        return self.pipeline(image=cropped)["image"]

    def pair(self, image_a: np.ndarray, image_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self(image_a), self(image_b)


# --------------------------------------------------------------------------- per-sample draws
def sample_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The generator one training sample draws all its augmentation from: a function of (seed, epoch, index)."""
    return np.random.default_rng([int(seed), int(epoch), int(index)])


# --------------------------------------------------------------------------- detection
def yolo_boxes(rows: np.ndarray, width: float, height: float) -> tuple[np.ndarray, np.ndarray]:
    """(classes (N,) int64, boxes (N, 4) x0 y0 x1 y1 px) from YOLO rows ``cls cx cy w h ...`` normalised to [0, 1]."""
    classes = rows[:, 0].astype(np.int64)
    cx, cy, w, h = rows[:, 1] * width, rows[:, 2] * height, rows[:, 3] * width, rows[:, 4] * height
    return classes, np.stack((cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2), 1).reshape(-1, 4)


def yolo_keypoints(
    rows: np.ndarray, width: float, height: float, kpt_shape: Sequence[int] | None
) -> np.ndarray | None:
    """Keypoints (N, K, D) in pixels (x, y[, visibility]) from YOLO pose rows; None without ``kpt_shape``."""
    if kpt_shape is None:
        return None
    count, dim = int(kpt_shape[0]), int(kpt_shape[1])
    points = np.asarray(rows, dtype=np.float64)[:, 5 : 5 + count * dim].reshape(len(rows), count, dim).copy()
    points[..., 0] *= width
    points[..., 1] *= height
    return points


def hide_outside(points: np.ndarray | None, size: float, clip: bool = False) -> np.ndarray | None:
    """Keypoints outside the square [0, size]: visibility 0 and coordinates (0, 0), as YOLO pose
    labels mark them; without a visibility column they are clipped to the border when ``clip``."""
    if points is None or not points.size:
        return points
    if points.shape[-1] == 3:
        outside = (points[..., 0] < 0) | (points[..., 0] > size) | (points[..., 1] < 0) | (points[..., 1] > size)
        points[..., 2] = np.where(outside, 0.0, points[..., 2])
        points[points[..., 2] == 0, :2] = 0.0
    elif clip:
        points[..., :2] = points[..., :2].clip(0, size)
    return points


class DetectAugment:
    """The detection training augmentation (ultralytics-style); every draw comes from ``rng``, in this order:

    1. mosaic, with probability ``mosaic`` while the mosaic is on: this image and three drawn at
       random around a random centre on a 2S x 2S canvas (boxes clipped to it); otherwise the
       image centred on an S x S canvas;
    2. one random scale (1 +- ``random_scale``) about the canvas centre and translation
       (+- ``translate`` x S) into S x S with ``cv2.warpAffine``; boxes cut to slivers (2 px or
       less wide or high, or 10 % or less of their area left) are dropped;
    3. HSV gains 1 +- (``hsv_h``, ``hsv_s``, ``hsv_v``) through lookup tables (hue in OpenCV's 0..180);
    3b. with probability ``lighting`` (default 0: no draw at all), a changed visit's look: a random
       overcast/evening/dusk camera condition (``synth.conditions.random_condition``: exposure,
       gamma, white balance, blur, noise, JPEG) and the objects world's weather (clear, haze or rain,
       ``synth.object_scene.apply_weather``), as the objects preset renders its later visits;
    4. a horizontal flip with probability ``fliplr``, then a vertical one with ``flipud``.

    Boxes go through the warp as ``box * scale + shift``, the way the detection results were
    trained (0.5 x (1 - scale) px, at most 0.25 px, from the warped pixels). Keypoints, for PnP,
    follow the pixels exactly (OpenCV addresses pixel centres); those that leave the picture get
    visibility 0 and coordinates (0, 0), and ``flip_idx`` reorders left/right keypoints on each flip.

    Args:
        mosaic: mosaic probability (ultralytics: 1.0).
        random_scale: zoom range 1 +- random_scale (ultralytics: scale).
        translate: translation range as a fraction of the output side.
        hsv_h / hsv_s / hsv_v: gain ranges of hue, saturation and value.
        fliplr / flipud: flip probabilities. Markers are chiral (a mirrored marker is another
            pattern), so the markers set uses 0 (configs/augment/detect.yaml).
        lighting: probability of step 3b (object-loop detectors: the visits' changed lighting).
        flip_idx: keypoint permutation applied on each flip (sets with left/right keypoints).
        fill: grey level of the canvas and of the border the warp uncovers (the letterbox's).
    """

    def __init__(
        self,
        mosaic: float = 1.0,
        random_scale: float = 0.5,
        translate: float = 0.1,
        hsv_h: float = 0.015,
        hsv_s: float = 0.7,
        hsv_v: float = 0.4,
        fliplr: float = 0.5,
        flipud: float = 0.0,
        flip_idx: Sequence[int] | None = None,
        fill: int = PAD_VALUE,
        lighting: float = 0.0,
    ) -> None:
        self.mosaic, self.random_scale, self.translate = float(mosaic), float(random_scale), float(translate)
        self.lighting = float(lighting)
        self.hsv = (float(hsv_h), float(hsv_s), float(hsv_v))
        self.fliplr, self.flipud = float(fliplr), float(flipud)
        self.flip_idx = list(flip_idx) if flip_idx is not None else None
        self.fill = int(fill)

    def __call__(
        self,
        index: int,
        count: int,
        load: Callable[[int], tuple[np.ndarray, np.ndarray]],
        size: int,
        rng: np.random.Generator,
        mosaic_on: bool = True,
        kpt_shape: Sequence[int] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """One training sample.

        Args:
            index: the sample; count: how many images ``load`` serves (mosaic partners are drawn from them).
            load: ``load(i) -> (BGR uint8 image resized so its longer side is size, YOLO rows (N, 5 [+ K * D]))``.
            size: the square output side S.
            rng: the sample's generator (:func:`sample_rng`).
            mosaic_on: False during the last ``close_mosaic`` epochs.
            kpt_shape: (K, D) of pose rows to carry keypoints along; None: boxes only.

        Returns:
            (S x S x 3 BGR uint8 image, classes (N,) int64, boxes (N, 4) x0 y0 x1 y1 px,
            keypoints (N, K, D) px or None).
        """
        if mosaic_on and rng.random() < self.mosaic:
            image, classes, boxes, points = self.load_mosaic(index, count, load, size, rng, kpt_shape)
        else:
            image, rows = load(index)
            classes, boxes = yolo_boxes(rows, image.shape[1], image.shape[0])
            points = yolo_keypoints(rows, image.shape[1], image.shape[0], kpt_shape)
            canvas = np.full((size, size, 3), self.fill, np.uint8)
            top, left = (size - image.shape[0]) // 2, (size - image.shape[1]) // 2
            canvas[top : top + image.shape[0], left : left + image.shape[1]] = image
            image, boxes = canvas, boxes + np.array([left, top, left, top])
            if points is not None:
                points[..., :2] += (left, top)
        image, classes, boxes, points = self.random_affine(image, classes, boxes, points, size, rng)
        image = self.augment_hsv(image, rng)
        if self.lighting > 0 and rng.random() < self.lighting:
            image = changed_visit_look(image, rng)
        for axis, probability in ((0, self.fliplr), (1, self.flipud)):
            if rng.random() < probability:
                image = image[:, ::-1] if axis == 0 else image[::-1]
                boxes = boxes.copy()
                boxes[:, [axis, axis + 2]] = size - boxes[:, [axis + 2, axis]]
                if points is not None:
                    points[..., axis] = size - points[..., axis]
                    if self.flip_idx is not None:
                        points = points[:, self.flip_idx]
        return np.ascontiguousarray(image), classes, boxes, hide_outside(points, size, clip=True)

    def load_mosaic(
        self,
        index: int,
        count: int,
        load: Callable[[int], tuple[np.ndarray, np.ndarray]],
        size: int,
        rng: np.random.Generator,
        kpt_shape: Sequence[int] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """Four images around a random centre on a 2S x 2S canvas (ultralytics' mosaic)."""
        centre_x, centre_y = (int(rng.uniform(size / 2, 3 * size / 2)) for _ in range(2))
        indices = [index, *rng.integers(0, count, 3).tolist()]
        canvas = np.full((2 * size, 2 * size, 3), self.fill, np.uint8)
        all_classes, all_boxes, all_points = [], [], []
        for position, image_index in enumerate(indices):
            image, rows = load(image_index)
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
            classes, boxes = yolo_boxes(rows, w, h)
            all_classes.append(classes)
            all_boxes.append(boxes + np.array([x1a - x1b, y1a - y1b] * 2))
            points = yolo_keypoints(rows, w, h, kpt_shape)
            if points is not None:
                points[..., :2] += (x1a - x1b, y1a - y1b)
                all_points.append(hide_outside(points, 2 * size))  # cut off with the image
        boxes = np.concatenate(all_boxes).reshape(-1, 4)
        boxes = boxes.clip(0, 2 * size)
        points = np.concatenate(all_points) if all_points else None
        return canvas, np.concatenate(all_classes), boxes, points

    def random_affine(
        self,
        image: np.ndarray,
        classes: np.ndarray,
        boxes: np.ndarray,
        points: np.ndarray | None,
        size: int,
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """Random scale and translation into an S x S output (from a 2S mosaic canvas or an S canvas)."""
        height, width = image.shape[:2]
        scale = rng.uniform(1 - self.random_scale, 1 + self.random_scale)
        # centre -> scale -> translate to the output centre (+ jitter)
        matrix = np.array([[scale, 0, 0], [0, scale, 0]], dtype=np.float64)
        matrix[0, 2] = -width / 2 * scale + rng.uniform(0.5 - self.translate, 0.5 + self.translate) * size
        matrix[1, 2] = -height / 2 * scale + rng.uniform(0.5 - self.translate, 0.5 + self.translate) * size
        warped = cv2.warpAffine(image, matrix, (size, size), flags=cv2.INTER_LINEAR, borderValue=(self.fill,) * 3)
        if len(boxes) == 0:
            return warped, classes, boxes, points
        new_boxes = boxes * scale + np.array([matrix[0, 2], matrix[1, 2]] * 2)
        clipped = new_boxes.clip(0, size)
        area_before = np.prod(new_boxes[:, 2:] - new_boxes[:, :2], 1)
        wh = clipped[:, 2:] - clipped[:, :2]
        # Drop boxes cut to slivers: < 2 px wide/high or under 10% of their visible area.
        keep = (wh[:, 0] > 2) & (wh[:, 1] > 2) & (np.prod(wh, 1) > 0.1 * np.maximum(area_before, 1e-9))
        if points is not None:
            # The matrix addresses pixel centres: continuous x -> scale * x + shift + (1 - scale) / 2.
            points = points[keep]
            points[..., :2] = points[..., :2] * scale + matrix[:, 2] + 0.5 * (1 - scale)
        return warped, classes[keep], clipped[keep], points

    def augment_hsv(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Random hue / saturation / value gains of a BGR uint8 image, through lookup tables."""
        gains = rng.uniform(-1, 1, 3) * np.array(self.hsv) + 1
        hue, saturation, value = cv2.split(cv2.cvtColor(image, cv2.COLOR_BGR2HSV))
        lut = np.arange(256, dtype=np.float64)
        lut_hue = ((lut * gains[0]) % 180).astype(np.uint8)
        lut_sat = np.clip(lut * gains[1], 0, 255).astype(np.uint8)
        lut_val = np.clip(lut * gains[2], 0, 255).astype(np.uint8)
        merged = cv2.merge((cv2.LUT(hue, lut_hue), cv2.LUT(saturation, lut_sat), cv2.LUT(value, lut_val)))
        return cv2.cvtColor(merged, cv2.COLOR_HSV2BGR)


# --------------------------------------------------------------------------- segmentation
class SegmentAugment:
    """The segmentation training augmentation; every draw comes from ``rng``, in this order:
    a horizontal flip (probability ``fliplr``), a vertical flip (``flipud``), then
    ``image * gain + bias`` with gain uniform in ``contrast`` and bias uniform in ``brightness``
    (grey levels), clipped to 0..255. Masks (nearest-neighbour ids, ``ignore_index`` included)
    and YOLO boxes ``cls cx cy w h`` (normalised) follow the flips; the jitter is on the image only.
    An aerial view has no preferred left/right or up/down, hence both flips at 0.5.
    """

    def __init__(
        self,
        fliplr: float = 0.5,
        flipud: float = 0.5,
        contrast: Sequence[float] = (0.75, 1.25),
        brightness: Sequence[float] = (-20.0, 20.0),
    ) -> None:
        self.fliplr, self.flipud = float(fliplr), float(flipud)
        self.contrast, self.brightness = _pair(contrast), _pair(brightness)

    def __call__(
        self, image: np.ndarray, mask: np.ndarray | None, boxes: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """(image H x W x 3 uint8, mask H x W or None, boxes (N, 5) YOLO rows) -> the same, augmented."""
        boxes = boxes.copy()
        if rng.random() < self.fliplr:
            image = image[:, ::-1]
            mask = mask[:, ::-1] if mask is not None else None
            boxes[:, 1] = 1.0 - boxes[:, 1]
        if rng.random() < self.flipud:
            image = image[::-1]
            mask = mask[::-1] if mask is not None else None
            boxes[:, 2] = 1.0 - boxes[:, 2]
        gain, bias = rng.uniform(*self.contrast), rng.uniform(*self.brightness)
        image = np.clip(image.astype(np.float32) * gain + bias, 0, 255).astype(np.uint8)
        return np.ascontiguousarray(image), (np.ascontiguousarray(mask) if mask is not None else None), boxes


def build_augment(config: Any) -> Any:
    """An augmenter from a Hydra config (``_target_`` + args), a plain dict of the same, or None."""
    if config is None or callable(config):
        return config
    from hydra.utils import instantiate

    return instantiate(config, _convert_="all")


CHANGED_TIMES_OF_DAY = ("overcast", "evening", "dusk")


def changed_visit_look(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A BGR uint8 image as the objects preset renders a changed-lighting visit: a random
    overcast/evening/dusk camera condition, then clear air, haze or rain (the preset's own functions)."""
    from vloc_train.data.synth.conditions import apply_condition, random_condition
    from vloc_train.data.synth.object_scene import WEATHERS, apply_weather

    condition = random_condition(rng, 1.0, time_of_day=str(rng.choice(CHANGED_TIMES_OF_DAY)))
    return apply_condition(apply_weather(image, str(rng.choice(WEATHERS)), rng), condition)
