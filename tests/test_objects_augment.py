"""DetectAugment's changed-visit look (``lighting``), the object-loop detector's augmentation of the visits' light."""

from __future__ import annotations

import numpy as np

from vloc_train.data.augment import DetectAugment, changed_visit_look


def _scene() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    image = np.clip(rng.normal(150, 40, (96, 128, 3)), 0, 255).astype(np.uint8)
    rows = np.array([[1, 0.3, 0.4, 0.2, 0.2], [4, 0.7, 0.6, 0.25, 0.3]])
    return image, rows


def _sample(augment: DetectAugment, seed: int):
    image, rows = _scene()
    return augment(0, 1, lambda index: (image, rows), 128, np.random.default_rng(seed), mosaic_on=False)


def test_lighting_off_draws_nothing_and_on_changes_only_the_pixels():
    plain = DetectAugment(mosaic=0.0, fliplr=0.0, flipud=0.0)
    off = DetectAugment(mosaic=0.0, fliplr=0.0, flipud=0.0, lighting=0.0)
    on = DetectAugment(mosaic=0.0, fliplr=0.0, flipud=0.0, lighting=1.0)
    for seed in range(5):
        a, b, c = _sample(plain, seed), _sample(off, seed), _sample(on, seed)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[2], b[2])  # the option off is the old augmentation
        assert np.array_equal(a[1], c[1]) and np.array_equal(a[2], c[2])  # same boxes and classes
        assert not np.array_equal(a[0], c[0])


def test_changed_visit_look_is_seeded_and_darker_on_average():
    image, _ = _scene()
    first = [changed_visit_look(image, np.random.default_rng(seed)) for seed in range(12)]
    again = [changed_visit_look(image, np.random.default_rng(seed)) for seed in range(12)]
    assert all(np.array_equal(x, y) for x, y in zip(first, again))
    assert all(x.shape == image.shape and x.dtype == np.uint8 for x in first)
    # overcast / evening / dusk gains are 0.55-0.85 with gamma > 1: darker than noon despite haze veils
    assert np.mean([x.mean() for x in first]) < image.mean() - 15
