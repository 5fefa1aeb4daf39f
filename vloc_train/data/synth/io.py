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


def write_png(path: Path, image: np.ndarray) -> None:
    """PNG with fixed settings: the same array always gives the same bytes."""
    ok, encoded = cv2.imencode(".png", image, PNG_PARAMS)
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
