"""Training augmentation for place recognition that imitates the changes between real visits.

:class:`PlaceAugment` (albumentations) applies, per image, in this order:

1. a random resized crop whose aspect ratio is drawn *relative to the source's own* aspect
   (``crop_ratio`` multiplies width/height), so a 64x32 Nordland frame is cropped as a 2:1
   window and never stretched (viewpoint shift / partial overlap);
2. a perspective warp (``perspective_scale``: a change of viewing angle);
3. colour jitter, gamma and an occasional grey conversion (season, weather, time of day,
   white balance of another camera);
4. Gaussian or motion blur (focus, speed);
5. Gaussian sensor noise (``noise_std`` as a fraction of the full 0..255 range).

Built from ``configs/augment/place_recognition.yaml`` (``_target_``) and handed to the place
datamodule as ``data.augmentation``. The stream is reproducible: with ``seed`` set the same
calls give the same images; without it, the seed is ``torch.initial_seed()`` of the process
or DataLoader worker (``seed_everything(workers=True)`` makes that reproducible).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

# albumentations otherwise looks for a newer release on the network at import time.
os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")

import albumentations as A  # noqa: E402
import numpy as np  # noqa: E402

from vloc_train.data.augment import source_aspect_crop  # noqa: E402


def _range(value: float | Sequence[float], name: str) -> tuple[float, float]:
    if isinstance(value, (int, float)):
        return float(value), float(value)
    values = tuple(float(v) for v in value)
    if len(values) != 2 or values[0] > values[1]:
        raise ValueError(f"{name} must be a number or a [low, high] range, got {value}")
    return values[0], values[1]


def _probability(value: float, name: str) -> float:
    if not 0.0 <= float(value) <= 1.0:
        raise ValueError(f"{name} must be a probability in [0, 1], got {value}")
    return float(value)


def _stream_seed(seed: int | None) -> list[int]:
    try:
        import torch

        info = torch.utils.data.get_worker_info()
        worker = info.id if info is not None else 0
        base = seed if seed is not None else torch.initial_seed()
    except ImportError:  # numpy-only use
        worker, base = 0, seed if seed is not None else 0
    return [int(base) % (2**63), worker]


class PlaceAugment:
    """Per-image augmentation for place-recognition training (see the module docstring).

    Args:
        size: output [height, width] (the network input), or one int for a square one.
        crop_scale: area fraction of the crop.
        crop_ratio: crop aspect ratio as a multiple of the source image's width/height.
        perspective_p / perspective_scale: probability and corner-shift range (fraction of the side).
        jitter_p, brightness, contrast, saturation, hue: colour jitter (torchvision semantics).
        gamma_p / gamma: probability and gamma range (1.0 = unchanged).
        grey_p: probability of a grey image (3 equal channels).
        blur_p / blur_sigma / motion_blur_p / motion_blur_kernel: at most one blur per image,
            Gaussian or motion blur (odd kernel length in the range), chosen in proportion to
            the two probabilities; the blur fires with probability min(1, blur_p + motion_blur_p).
        noise_p / noise_std: probability and std range of Gaussian noise, fraction of 255.
        seed: fixes the stream; None draws it from torch's (worker) seed.
    """

    def __init__(
        self,
        size: Sequence[int] | int = (224, 224),
        crop_scale: Sequence[float] = (0.6, 1.0),
        crop_ratio: Sequence[float] = (0.85, 1.15),
        perspective_p: float = 0.5,
        perspective_scale: Sequence[float] = (0.02, 0.08),
        jitter_p: float = 0.8,
        brightness: float = 0.4,
        contrast: float = 0.4,
        saturation: float = 0.4,
        hue: float = 0.05,
        gamma_p: float = 0.3,
        gamma: Sequence[float] = (0.7, 1.4),
        grey_p: float = 0.1,
        blur_p: float = 0.3,
        blur_sigma: Sequence[float] = (0.1, 1.2),
        motion_blur_p: float = 0.2,
        motion_blur_kernel: Sequence[int] = (3, 5),
        noise_p: float = 0.3,
        noise_std: Sequence[float] = (0.01, 0.04),
        seed: int | None = None,
    ) -> None:
        # One int is a square input, as the pair datamodules' image_size (data=pairs says 224).
        size = [size, size] if isinstance(size, int) else list(size)
        if len(size) != 2 or min(int(s) for s in size) < 8:
            raise ValueError(f"size must be one int or [height, width] of at least 8 px, got {size}")
        self.size = (int(size[0]), int(size[1]))
        self.crop_scale = _range(crop_scale, "crop_scale")
        self.crop_ratio = _range(crop_ratio, "crop_ratio")
        if not 0.0 < self.crop_scale[0] <= self.crop_scale[1] <= 1.0 or self.crop_ratio[0] <= 0:
            raise ValueError(f"crop_scale must lie in (0, 1] and crop_ratio be positive, got {crop_scale}, {crop_ratio}")
        gamma_low, gamma_high = _range(gamma, "gamma")
        kernel = tuple(int(k) for k in motion_blur_kernel)
        if len(kernel) != 2 or kernel[0] < 3 or kernel[1] < kernel[0] or any(k % 2 == 0 for k in kernel):
            raise ValueError(f"motion_blur_kernel must be [low, high], odd, >= 3, got {motion_blur_kernel}")
        self.seed = seed
        # Everything after the crop does not depend on the source shape: one pipeline.
        appearance = [
            A.Perspective(scale=_range(perspective_scale, "perspective_scale"), keep_size=True,
                          border_mode=1, p=_probability(perspective_p, "perspective_p")),  # 1 = BORDER_REPLICATE
            A.ColorJitter(brightness=brightness, contrast=contrast, saturation=saturation, hue=hue,
                          p=_probability(jitter_p, "jitter_p")),
            A.RandomGamma(gamma_limit=(100 * gamma_low, 100 * gamma_high), p=_probability(gamma_p, "gamma_p")),
            A.ToGray(num_output_channels=3, p=_probability(grey_p, "grey_p")),
        ]
        blur_p, motion_blur_p = _probability(blur_p, "blur_p"), _probability(motion_blur_p, "motion_blur_p")
        if blur_p + motion_blur_p > 0:
            # At most one blur per image; OneOf picks a child in proportion to its p, and the
            # group fires with the probability that either of the two would.
            appearance.append(
                A.OneOf(
                    [
                        A.GaussianBlur(blur_limit=0, sigma_limit=_range(blur_sigma, "blur_sigma"), p=blur_p),
                        A.MotionBlur(blur_limit=kernel, p=motion_blur_p),
                    ],
                    p=min(1.0, blur_p + motion_blur_p),
                )
            )
        appearance.append(A.GaussNoise(std_range=_range(noise_std, "noise_std"), p=_probability(noise_p, "noise_p")))
        self._appearance = A.Compose(appearance)
        self._crops: dict[tuple[int, int], A.Compose] = {}
        self._rng: np.random.Generator | None = None

    def reseed(self, seed: int) -> None:
        """Restart the stream from ``seed`` (the next call re-seeds every pipeline)."""
        self.seed, self._rng, self._crops = seed, None, {}

    def _start(self) -> np.random.Generator:
        if self._rng is None:
            self._rng = np.random.default_rng(_stream_seed(self.seed))
            self._appearance.set_random_seed(int(self._rng.integers(2**31)))
        return self._rng

    def _crop(self, height: int, width: int) -> A.Compose:
        rng = self._start()
        pipeline = self._crops.get((height, width))
        if pipeline is None:
            pipeline = source_aspect_crop(
                self.size, self.crop_scale, self.crop_ratio, height, width, int(rng.integers(2**31))
            )
            self._crops[(height, width)] = pipeline
        return pipeline

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """An augmented copy of a BGR/RGB uint8 image (H, W, 3), resized to ``size``."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"PlaceAugment takes uint8 (H, W, 3) images, got {image.dtype} {image.shape}")
        cropped = self._crop(image.shape[0], image.shape[1])(image=image)["image"]
        return np.ascontiguousarray(self._appearance(image=cropped)["image"])

    def pair(self, image_a: np.ndarray, image_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each image of a pair gets its own draw."""
        return self(image_a), self(image_b)
