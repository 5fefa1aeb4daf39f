"""Deterministic writers for generated datasets (no timestamps, fixed encoder settings)."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]
# Camera images carry sensor noise, where LZ77 matching finds little: Huffman-only coding
# is faster and no larger. Masks and depth maps (large flat regions) keep the default.
# The SUB row filter costs a third less than adaptive filtering for 3 % more bytes.
PHOTO_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
                    cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]


def encode_png(image: np.ndarray, photo: bool | None = None) -> bytes:
    """PNG bytes with fixed settings: the same array always gives the same bytes."""
    is_photo = image.ndim == 3 if photo is None else photo
    ok, encoded = cv2.imencode(".png", image, PHOTO_PNG_PARAMS if is_photo else PNG_PARAMS)
    if not ok:
        raise OSError("PNG encoding failed")
    return encoded.tobytes()


def write_png(path: Path, image: np.ndarray) -> None:
    """PNG with fixed settings (colour images Huffman-only, masks and depth deflated)."""
    ok, encoded = cv2.imencode(".png", image, PHOTO_PNG_PARAMS if image.ndim == 3 else PNG_PARAMS)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encoded.tobytes())


def write_depth_png(path: Path, depth_m: np.ndarray, depth_scale: float = 1000.0) -> None:
    """uint16 depth in 1/``depth_scale`` metres; 0 = invalid (sky, or beyond 65.535 m at scale 1000)."""
    scaled = np.round(np.asarray(depth_m, np.float64) * depth_scale)
    scaled[(scaled <= 0) | (scaled > 65535) | ~np.isfinite(scaled)] = 0
    write_png(path, scaled.astype(np.uint16))


def write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")


def write_yaml(path: Path, data: dict[str, Any], header: str = "") -> None:
    body = yaml.safe_dump(_plain(data), sort_keys=False, default_flow_style=None, width=120)
    write_text(path, (f"# {header}\n" if header else "") + body)


def write_csv(path: Path, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    for row in rows:
        writer.writerow(row)
    write_text(path, buffer.getvalue())


def _plain(value: Any) -> Any:
    """numpy scalars and tuples to YAML-safe Python types."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return round(float(value), 6)
    if isinstance(value, float):
        return round(value, 6)
    return value


class BackgroundWriter:
    """Encodes and writes PNGs on a worker thread while the caller renders the next image.

    ``cv2.imencode`` releases the GIL, so on two cores encoding overlaps rendering. Files are
    the same bytes as with :func:`write_png`; the first error is re-raised on exit (or on the
    next call), and leaving the ``with`` block waits for every pending write.
    """

    def __init__(self, max_pending: int = 8):
        from concurrent.futures import ThreadPoolExecutor

        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="png-writer")
        self._pending: list = []
        self._max_pending = max_pending

    def png(self, path: Path, image: np.ndarray) -> None:
        self._submit(write_png, path, np.ascontiguousarray(image).copy())

    def depth_png(self, path: Path, depth_m: np.ndarray, depth_scale: float = 1000.0) -> None:
        self._submit(write_depth_png, path, np.array(depth_m, copy=True), depth_scale)

    def _submit(self, function, *args) -> None:
        self._pending.append(self._pool.submit(function, *args))
        while len(self._pending) > self._max_pending:
            self._pending.pop(0).result()
        done = [future for future in self._pending if future.done()]
        for future in done:
            self._pending.remove(future)
            future.result()

    def __enter__(self) -> BackgroundWriter:
        return self

    def __exit__(self, *exc_info) -> None:
        try:
            for future in self._pending:
                future.result()
        finally:
            self._pool.shutdown(wait=True)
