"""Semantic segmentation datasets: images plus single-channel PNG masks of class ids.

Dataset YAML: ``path`` (root, as for YOLO), ``train``/``val``/``test`` (image folders or
lists relative to the root), ``names`` (list or ``{id: name}``), ``nc``, ``ignore_index``
(pixels that carry no class, e.g. 255 or CamVid's void), optional ``palette`` (one
``[r, g, b]`` per class, for drawing), ``masks`` (the folder name that replaces ``images``
in an image path to find its mask, default ``masks``), and, for multi-task sets,
``depth_scale`` (depth PNG units per metre) and ``box_names`` (classes of YOLO box labels).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from vloc_runtime.formats import atomic_write_bytes, atomic_write_text
from vloc_runtime.segmentation import default_palette

from vloc_train.data.formats._common import format_error
from vloc_train.data.formats.images import decode_image, encode_png
from vloc_train.data.formats.yolo import (
    load_dataset_yaml,
    parse_names,
    parse_split_sources,
    split_source_images,
    yaml_field_line,
)

SEGMENTATION_KEYS = ("ignore_index", "masks", "palette")


def looks_like_segmentation_yaml(data: dict[str, Any]) -> bool:
    """A dataset YAML describes a segmentation set when it has mask-specific keys."""
    return any(key in data for key in SEGMENTATION_KEYS) or data.get("task") in ("segment", "segmentation")


@dataclass(frozen=True)
class SegmentationDataset:
    yaml_path: Path
    root: Path
    names: list[str]
    ignore_index: int | None
    palette: list[list[int]]
    splits: dict[str, list[Path]] = field(default_factory=dict)
    masks_dir_name: str = "masks"
    depth_scale: float | None = None
    box_names: list[str] | None = None
    raw: dict[str, Any] = field(default_factory=dict)

    @property
    def nc(self) -> int:
        return len(self.names)

    def images(self, split: str) -> list[Path]:
        if split not in self.splits:
            raise format_error(
                self.yaml_path, f"no {split!r} split; defined: {', '.join(self.splits) or 'none'}"
            )
        images: list[Path] = []
        for source in self.splits[split]:
            images.extend(split_source_images(source))
        return images

    def mask_path_for(self, image_path: str | os.PathLike) -> Path:
        return sibling_path(image_path, self.masks_dir_name, ".png")

    def depth_path_for(self, image_path: str | os.PathLike) -> Path:
        return sibling_path(image_path, "depth", ".png")


def sibling_path(image_path: str | os.PathLike, folder: str, suffix: str) -> Path:
    """Replace the last ``images`` folder of ``image_path`` with ``folder`` and set ``suffix``."""
    parts = list(Path(image_path).parts)
    for index in range(len(parts) - 2, -1, -1):
        if parts[index] == "images":
            parts[index] = folder
            return Path(*parts).with_suffix(suffix)
    path = Path(image_path)
    return path.with_name(f"{path.stem}_{folder}{suffix}")


def read_segmentation_dataset(yaml_path: str | os.PathLike) -> SegmentationDataset:
    """Parse a segmentation dataset YAML; FormatError naming the field (and line) on bad content."""
    yaml_path, data, names = load_dataset_yaml(yaml_path)
    ignore_index = data.get("ignore_index")
    if ignore_index is not None and (not isinstance(ignore_index, int) or ignore_index < 0):
        raise format_error(
            yaml_path,
            f"field ignore_index: expected a non-negative integer, found {ignore_index!r}",
            yaml_field_line(yaml_path, "ignore_index"),
        )
    if ignore_index is not None and ignore_index < len(names):
        raise format_error(
            yaml_path,
            f"field ignore_index: {ignore_index} is also the id of class {names[ignore_index]!r}",
            yaml_field_line(yaml_path, "ignore_index"),
        )
    palette = data.get("palette")
    if palette is None:
        palette = default_palette(len(names))
    elif isinstance(palette, dict):
        palette = [palette[k] for k in sorted(palette, key=int)]
    ok = (
        isinstance(palette, list)
        and len(palette) >= len(names)
        and all(
            isinstance(c, (list, tuple))
            and len(c) == 3
            and all(isinstance(v, int) and 0 <= v <= 255 for v in c)
            for c in palette
        )
    )
    if not ok:
        raise format_error(
            yaml_path,
            f"field palette: expected {len(names)} [r, g, b] triples of integers 0..255",
            yaml_field_line(yaml_path, "palette"),
        )
    box_names = (
        parse_names(yaml_path, data["box_names"], key="box_names")
        if data.get("box_names") is not None
        else None
    )
    depth_scale = data.get("depth_scale")
    if depth_scale is not None and (not isinstance(depth_scale, (int, float)) or depth_scale <= 0):
        raise format_error(
            yaml_path,
            f"field depth_scale: expected a positive number, found {depth_scale!r}",
            yaml_field_line(yaml_path, "depth_scale"),
        )
    root, splits = parse_split_sources(yaml_path, data, name_bad_entry=False)
    if not splits:
        raise format_error(yaml_path, "no split defined; expected at least one of train, val, test")
    return SegmentationDataset(
        yaml_path, root, names, ignore_index, [list(map(int, c)) for c in palette], splits,
        str(data.get("masks", "masks")), float(depth_scale) if depth_scale is not None else None, box_names, data,
    )  # fmt: skip


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """A (H, W) array of class ids from a single-channel PNG; FormatError if it is anything else."""
    path = Path(path)
    mask, problem = decode_image(path, cv2.IMREAD_UNCHANGED)
    if problem:
        raise format_error(path, problem)
    if mask.ndim != 2:
        raise format_error(
            path, f"expected a single-channel mask of class ids, found {mask.shape[2]} channels"
        )
    if mask.dtype not in (np.uint8, np.uint16):
        raise format_error(path, f"expected an 8- or 16-bit mask, found {mask.dtype}")
    return mask


def write_mask(path: str | os.PathLike, mask: np.ndarray) -> None:
    """Write class ids as a single-channel PNG (uint8 when they fit, else uint16), atomically."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"a mask must be 2-D (H, W), got shape {mask.shape}")
    dtype = np.uint8 if mask.max(initial=0) <= 255 else np.uint16
    atomic_write_bytes(path, encode_png(mask.astype(dtype)))


def write_segmentation_dataset_yaml(
    path: str | os.PathLike,
    names: Sequence[str],
    splits: dict[str, str],
    ignore_index: int | None = 255,
    palette: Sequence[Sequence[int]] | None = None,
    extra: dict[str, Any] | None = None,
) -> None:
    data: dict[str, Any] = {"path": ".", **splits, "nc": len(names), "names": list(names)}
    data["ignore_index"] = ignore_index
    data["palette"] = [list(map(int, c)) for c in (palette or default_palette(len(names)))]
    data.update(extra or {})
    atomic_write_text(
        path, yaml.safe_dump(data, sort_keys=False, default_flow_style=None, allow_unicode=True)
    )
