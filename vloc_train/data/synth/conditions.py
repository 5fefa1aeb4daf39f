"""Appearance conditions: time of day, exposure and the camera's degradations.

A :class:`Condition` is drawn from a seeded generator and recorded beside each image
(``meta/*.csv`` or the pairs CSV), so any image can be re-created or filtered by
condition. Applying one is pure numpy/OpenCV and deterministic.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import cv2
import numpy as np

# Named times of day: (brightness gain, gamma, colour temperature in kelvin).
TIMES_OF_DAY: dict[str, tuple[float, float, float]] = {
    "noon": (1.05, 1.0, 6000.0),
    "morning": (0.95, 1.05, 5000.0),
    "overcast": (0.85, 1.15, 7000.0),
    "evening": (0.8, 1.2, 3800.0),
    "dusk": (0.55, 1.35, 3300.0),
}


@dataclass(frozen=True)
class Condition:
    """Everything that changes an image's look but not its geometry."""

    time_of_day: str = "noon"
    brightness: float = 1.0
    gamma: float = 1.0
    temperature_k: float = 6000.0
    motion_blur_px: float = 0.0
    motion_blur_deg: float = 0.0
    gaussian_blur_sigma: float = 0.0
    noise_sigma: float = 0.0
    jpeg_quality: int = 0  # 0 = no JPEG round trip
    noise_seed: int = 0

    def as_record(self) -> dict[str, str]:
        """Flat, formatted fields for CSV files."""
        out = {}
        for key, value in asdict(self).items():
            out[key] = f"{value:.4g}" if isinstance(value, float) else str(value)
        return out

    @staticmethod
    def record_fields() -> list[str]:
        return [f.name for f in fields(Condition)]


def random_condition(rng: np.random.Generator, strength: float = 1.0, time_of_day: str | None = None) -> Condition:
    """A seeded condition; ``strength`` (0..1) scales how far blur and noise can go."""
    name = time_of_day or str(rng.choice(list(TIMES_OF_DAY)))
    gain, gamma, kelvin = TIMES_OF_DAY[name]
    blur_roll = rng.random()
    return Condition(
        time_of_day=name,
        brightness=float(gain * rng.uniform(0.85, 1.15)),
        gamma=float(gamma * rng.uniform(0.92, 1.08)),
        temperature_k=float(kelvin * rng.uniform(0.93, 1.07)),
        motion_blur_px=float(rng.uniform(2.0, 7.0) * strength) if blur_roll < 0.25 * strength else 0.0,
        motion_blur_deg=float(rng.uniform(0, 180)),
        gaussian_blur_sigma=float(rng.uniform(0.5, 1.6) * strength) if 0.25 <= blur_roll < 0.25 + 0.3 * strength else 0.0,
        noise_sigma=float(rng.uniform(1.0, 7.0) * strength),
        jpeg_quality=int(rng.integers(35, 90)) if rng.random() < 0.4 * strength else 0,
        noise_seed=int(rng.integers(0, 2**31 - 1)),
    )


def temperature_gains(kelvin: float) -> np.ndarray:
    """BGR channel gains of a white-balance shift relative to 6000 K (warm < 6000 < cool)."""
    shift = np.clip((kelvin - 6000.0) / 3000.0, -1.0, 1.0)
    return np.array([1.0 + 0.22 * shift, 1.0 + 0.02 * shift, 1.0 - 0.22 * shift], np.float32)


def apply_condition(image_bgr: np.ndarray, condition: Condition) -> np.ndarray:
    """The image as the camera would have taken it under ``condition`` (uint8 BGR in and out)."""
    # Exposure, white balance and gamma act per channel value: one lookup table does all three.
    levels = np.arange(256, dtype=np.float64) / 255.0
    tables = [np.clip(levels * gain * condition.brightness, 0.0, 1.0) ** condition.gamma * 255.0
              for gain in temperature_gains(condition.temperature_k)]
    table = np.round(np.stack(tables, axis=-1)).astype(np.uint8).reshape(256, 1, 3)
    out = cv2.LUT(np.ascontiguousarray(image_bgr), table)
    if condition.motion_blur_px >= 1.0:
        out = cv2.filter2D(out, -1, motion_kernel(condition.motion_blur_px, condition.motion_blur_deg),
                           borderType=cv2.BORDER_REFLECT_101)
    if condition.gaussian_blur_sigma > 0:
        out = cv2.GaussianBlur(out, (0, 0), condition.gaussian_blur_sigma, borderType=cv2.BORDER_REFLECT_101)
    if condition.noise_sigma > 0:
        out = add_sensor_noise(out, condition.noise_sigma, condition.noise_seed)
    if condition.jpeg_quality > 0:
        ok, encoded = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(condition.jpeg_quality)])
        if ok:
            out = cv2.imdecode(encoded, cv2.IMREAD_COLOR)
    return out


def add_sensor_noise(image: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    """Gaussian noise of ``sigma`` grey levels, seeded per image, saturated to uint8.

    OpenCV's generator (reseeded for every image, so the result is a function of ``seed``) is
    several times faster than numpy's here, and this runs on every image.
    """
    flat = image.reshape(image.shape[0], -1)  # one channel, so the scalar sigma applies everywhere
    noise = np.empty(flat.shape, np.float32)
    cv2.setRNGSeed(int(seed) & 0x7FFFFFFF)
    cv2.randn(noise, 0.0, float(sigma))
    noisy = cv2.add(flat.astype(np.float32), noise)
    return np.clip(noisy, 0.0, 255.0, out=noisy).round().astype(np.uint8).reshape(image.shape)


def motion_kernel(length_px: float, angle_deg: float) -> np.ndarray:
    """A normalised line kernel: the smear of a camera moving ``length_px`` during the exposure."""
    size = int(np.ceil(length_px)) | 1
    kernel = np.zeros((size, size), np.float32)
    centre = (size - 1) / 2.0
    direction = np.array([np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))])
    for t in np.linspace(-length_px / 2.0, length_px / 2.0, max(2, int(length_px * 4))):
        x, y = centre + t * direction
        kernel[int(round(np.clip(y, 0, size - 1))), int(round(np.clip(x, 0, size - 1)))] += 1.0
    return kernel / kernel.sum()
