"""YOLO detection / pose datasets: a dataset YAML plus one ``.txt`` label file per image.

The YAML (ultralytics convention) has ``path`` (the root; relative to the YAML's folder,
default that folder), ``train``/``val``/``test`` (each a folder of images, a ``.txt`` list of
image paths, or a list of those, relative to the root), ``names`` (a list, or a dict
``{id: name}`` with ids 0..nc-1), optional ``nc`` and, for pose labels, ``kpt_shape: [K, D]``
(D = 2 for ``x y`` or 3 for ``x y v``). A YAML without split keys whose folder holds
``images/`` describes one unsplit set, reported as split ``all``.

A label line is ``cls cx cy w h`` (normalised to [0, 1] by the image size) followed, for
pose data, by K keypoints of D numbers. Visibility ``v`` follows COCO: 0 = not labelled,
1 = labelled but occluded, 2 = visible. An image's label file is found by replacing the
last ``images`` folder of its path with ``labels`` and the suffix with ``.txt``; a missing
label file means an image with no objects only when the validator is told so.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from vloc_runtime.formats import FormatError, atomic_write_text
from vloc_runtime.images import IMAGE_SUFFIXES, list_images

from vloc_train.data.formats._common import format_error, raise_first

SPLITS = ("train", "val", "test")
# Labels written with 6 decimals round-trip pixel coordinates of images up to ~10k px to 0.01 px.
COORDINATE_TOLERANCE = 1e-6


def yaml_field_line(path: Path, key: str) -> int | None:
    """Line number (1-based) of a top-level ``key:`` in a YAML file, for error messages."""
    try:
        for number, text in enumerate(path.read_text(errors="replace").splitlines(), start=1):
            if text.startswith(f"{key}:"):
                return number
    except OSError:
        return None
    return None


def load_yaml_mapping(path: str | os.PathLike) -> dict[str, Any]:
    """A YAML file that must hold a mapping; FormatError with the parser's line otherwise."""
    path = Path(path)
    if not path.is_file():
        raise format_error(path, "dataset YAML not found")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        raise format_error(
            path, f"not valid YAML ({getattr(error, 'problem', None) or error})", line
        ) from None
    except (OSError, UnicodeDecodeError) as error:
        raise format_error(path, f"cannot read ({error})") from None
    if not isinstance(data, dict):
        raise format_error(path, "expected a mapping of keys (path, train, val, test, names)")
    return data


def parse_names(path: Path, raw: Any, nc: Any = None, key: str = "names") -> list[str]:
    """``names`` as a list (index = class id); a dict must use the ids 0..n-1."""
    line = yaml_field_line(path, key)
    if isinstance(raw, dict):
        try:
            ids = sorted(int(k) for k in raw)
        except (TypeError, ValueError):
            raise format_error(path, f"field {key}: dict keys must be integer class ids", line) from None
        if ids != list(range(len(ids))):
            raise format_error(
                path, f"field {key}: class ids must be 0..{len(ids) - 1} without gaps, found {ids}", line
            )
        names = [str(raw[k] if k in raw else raw[str(k)]) for k in ids]
    elif isinstance(raw, list):
        names = [str(name) for name in raw]
    else:
        raise format_error(path, f"field {key}: expected a list of class names or a dict {{id: name}}", line)
    if not names:
        raise format_error(path, f"field {key}: no classes", line)
    if nc is not None and nc != len(names):
        raise format_error(
            path, f"field nc: {nc} but {key} lists {len(names)} classes", yaml_field_line(path, "nc")
        )
    return names


def parse_kpt_shape(path: Path, raw: Any) -> tuple[int, int] | None:
    if raw is None:
        return None
    ok = isinstance(raw, (list, tuple)) and len(raw) == 2 and all(isinstance(v, int) for v in raw)
    if not ok or raw[0] < 1 or raw[1] not in (2, 3):
        raise format_error(
            path,
            f"field kpt_shape: expected [K, D] with K >= 1 and D in (2, 3), found {raw!r}",
            yaml_field_line(path, "kpt_shape"),
        )
    return int(raw[0]), int(raw[1])


def split_source_images(source: Path) -> list[Path]:
    """The images one split entry of a dataset YAML names: a folder (every subfolder too, sorted by
    path), a ``.txt`` list of image paths (relative to the list), or one image."""
    if source.is_dir():
        return list_images(source, "**/*", required=False)
    if source.is_file() and source.suffix == ".txt":
        base = source.parent
        images = []
        for text in source.read_text().splitlines():
            text = text.strip()
            if text:
                candidate = Path(text)
                images.append(candidate if candidate.is_absolute() else (base / candidate).resolve())
        return images
    if source.is_file() and source.suffix.lower() in IMAGE_SUFFIXES:
        return [source]
    return []


@dataclass(frozen=True)
class YoloDataset:
    """A parsed YOLO dataset YAML. ``splits`` maps split name to its image sources (absolute)."""

    yaml_path: Path
    root: Path
    names: list[str]
    kpt_shape: tuple[int, int] | None = None
    splits: dict[str, list[Path]] = field(default_factory=dict)
    raw: dict[str, Any] = field(default_factory=dict)

    @property
    def nc(self) -> int:
        return len(self.names)

    @property
    def row_width(self) -> int:
        """Numbers per label line: 5, plus K * D for pose data."""
        return 5 + (self.kpt_shape[0] * self.kpt_shape[1] if self.kpt_shape else 0)

    def images(self, split: str) -> list[Path]:
        """Sorted image paths of ``split``; FormatError if the YAML does not define it."""
        if split not in self.splits:
            raise format_error(
                self.yaml_path,
                f"no {split!r} split; defined: {', '.join(self.splits) or 'none'}",
                yaml_field_line(self.yaml_path, split),
            )
        images: list[Path] = []
        for source in self.splits[split]:
            images.extend(split_source_images(source))
        return images

    def labels(self, image_path: Path) -> np.ndarray:
        """Labels of one image (strict); an image without a label file has no objects."""
        label_path = label_path_for(image_path)
        if not label_path.exists():
            return np.zeros((0, self.row_width), dtype=np.float32)
        return read_yolo_labels(label_path, self.nc, self.kpt_shape)


def load_dataset_yaml(yaml_path: str | os.PathLike) -> tuple[Path, dict[str, Any], list[str]]:
    """The resolved YAML path, its mapping and its class names (field ``names`` is required)."""
    yaml_path = Path(yaml_path).resolve()
    data = load_yaml_mapping(yaml_path)
    if "names" not in data:
        raise format_error(yaml_path, "missing field names (list of class names or {id: name})")
    return yaml_path, data, parse_names(yaml_path, data["names"], data.get("nc"))


def parse_split_sources(
    yaml_path: Path, data: dict[str, Any], *, name_bad_entry: bool = True
) -> tuple[Path, dict[str, list[Path]]]:
    """The dataset root (field ``path``, relative to the YAML's folder) and the sources of each split given.

    A split is a folder, a ``.txt`` list or a list of them; relative entries are resolved against the
    root. A non-string entry is a FormatError on that split's field (quoting the entry when
    ``name_bad_entry``).
    """
    root_text = data.get("path")
    root = yaml_path.parent if not root_text else Path(str(root_text))
    if not root.is_absolute():
        root = (yaml_path.parent / root).resolve()
    splits: dict[str, list[Path]] = {}
    for split in SPLITS:
        value = data.get(split)
        if value in (None, ""):
            continue
        entries = value if isinstance(value, list) else [value]
        sources = []
        for entry in entries:
            if not isinstance(entry, str):
                found = f", found {entry!r}" if name_bad_entry else ""
                raise format_error(
                    yaml_path,
                    f"field {split}: expected a folder, a .txt list or a list of them{found}",
                    yaml_field_line(yaml_path, split),
                )
            source = Path(entry)
            sources.append(source if source.is_absolute() else (root / source).resolve())
        splits[split] = sources
    return root, splits


def read_yolo_dataset(yaml_path: str | os.PathLike) -> YoloDataset:
    """Parse a YOLO dataset YAML; FormatError naming the field (and line) on bad content."""
    yaml_path, data, names = load_dataset_yaml(yaml_path)
    kpt_shape = parse_kpt_shape(yaml_path, data.get("kpt_shape"))
    root, splits = parse_split_sources(yaml_path, data)
    if not splits and (root / "images").is_dir():
        splits["all"] = [root / "images"]  # a single unsplit set (e.g. an evaluation-only set)
    if not splits:
        raise format_error(
            yaml_path, "no split defined; expected at least one of train, val, test (or an images/ folder)"
        )
    return YoloDataset(yaml_path, root, names, kpt_shape, splits, data)


def label_path_for(image_path: str | os.PathLike, labels_dir_name: str = "labels") -> Path:
    """``.../images/<rest>/x.png`` -> ``.../labels/<rest>/x.txt`` (the last ``images`` folder)."""
    image_path = Path(image_path)
    parts = list(image_path.parts)
    for index in range(len(parts) - 2, -1, -1):
        if parts[index] == "images":
            parts[index] = labels_dir_name
            return Path(*parts).with_suffix(".txt")
    return image_path.with_suffix(".txt")


def parse_yolo_labels(
    path: str | os.PathLike, num_classes: int, kpt_shape: Sequence[int] | None = None
) -> tuple[np.ndarray, list[FormatError]]:
    """Every valid row of a label file as (N, 5 [+ K*D]) float32, and a FormatError per bad row.

    Checks the field count, numbers, class id (integer in [0, num_classes)), box centre and
    size in [0, 1], box edges inside the image, positive size, keypoint coordinates in
    [0, 1] (unless not labelled, v = 0) and visibility in {0, 1, 2}.
    """
    path = Path(path)
    kpt_count, kpt_dim = (int(kpt_shape[0]), int(kpt_shape[1])) if kpt_shape else (0, 0)
    width = 5 + kpt_count * kpt_dim
    problems: list[FormatError] = []
    rows: list[list[float]] = []
    try:
        text = path.read_text()
    except FileNotFoundError:
        return np.zeros((0, width), dtype=np.float32), [format_error(path, "label file not found")]
    except (OSError, UnicodeDecodeError) as error:
        return np.zeros((0, width), dtype=np.float32), [
            format_error(path, f"cannot read label file ({error})")
        ]
    tol = COORDINATE_TOLERANCE
    for line, raw in enumerate(text.splitlines(), start=1):
        fields = raw.split()
        if not fields:
            continue

        def bad(message: str, line: int = line) -> None:
            problems.append(format_error(path, message, line))

        if len(fields) != width:
            what = "cls cx cy w h" + (f" + {kpt_count} keypoints x {kpt_dim}" if kpt_count else "")
            bad(f"expected {width} numbers ({what}), found {len(fields)}")
            continue
        try:
            values = [float(v) for v in fields]
        except ValueError:
            bad(f"non-numeric value in {raw.strip()!r}")
            continue
        if not all(math.isfinite(v) for v in values):
            bad("values must be finite")
            continue
        cls, cx, cy, w, h = values[:5]
        row_ok = True
        if cls != int(cls) or not 0 <= cls < num_classes:
            bad(f"class id {fields[0]} out of range; expected an integer in [0, {num_classes - 1}]")
            row_ok = False
        if w <= 0 or h <= 0:
            bad(f"non-positive box size w={w:g} h={h:g}")
            row_ok = False
        outside = [
            name for name, v in (("cx", cx), ("cy", cy), ("w", w), ("h", h)) if not -tol <= v <= 1 + tol
        ]
        if outside:
            bad(f"box {', '.join(outside)} outside [0, 1] (coordinates must be normalised by the image size)")
            row_ok = False
        elif w > 0 and h > 0:
            edges = (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)
            if min(edges) < -1e-4 or max(edges) > 1 + 1e-4:
                bad(f"box edges {tuple(round(e, 4) for e in edges)} extend outside the image [0, 1]")
                row_ok = False
        for k in range(kpt_count):
            kx, ky = values[5 + k * kpt_dim], values[6 + k * kpt_dim]
            visibility = values[7 + k * kpt_dim] if kpt_dim == 3 else 2.0
            if kpt_dim == 3 and visibility not in (0.0, 1.0, 2.0):
                bad(f"keypoint {k}: visibility {visibility:g} not in {{0, 1, 2}}")
                row_ok = False
            elif visibility > 0 and not (-tol <= kx <= 1 + tol and -tol <= ky <= 1 + tol):
                bad(f"keypoint {k}: ({kx:g}, {ky:g}) outside [0, 1]")
                row_ok = False
        if row_ok:
            rows.append(values)
    array = np.asarray(rows, dtype=np.float32).reshape(-1, width)
    return array, problems


def read_yolo_labels(
    path: str | os.PathLike, num_classes: int, kpt_shape: Sequence[int] | None = None
) -> np.ndarray:
    """(N, 5 [+ K*D]) float32 labels of one file; raises the first FormatError (file and line)."""
    array, problems = parse_yolo_labels(path, num_classes, kpt_shape)
    raise_first(problems)
    return array


def format_yolo_labels(labels: np.ndarray) -> str:
    """Label-file text: class as an integer, coordinates with 6 decimals."""
    lines = []
    for row in np.asarray(labels, dtype=np.float64).reshape(len(labels), -1) if len(labels) else []:
        numbers = [str(int(round(row[0])))] + [
            f"{v:.6f}".rstrip("0").rstrip(".") if v != int(v) else str(int(v)) for v in row[1:]
        ]
        lines.append(" ".join(numbers))
    return "\n".join(lines) + ("\n" if lines else "")


def write_yolo_labels(path: str | os.PathLike, labels: np.ndarray) -> None:
    atomic_write_text(path, format_yolo_labels(labels))


def write_yolo_dataset_yaml(
    path: str | os.PathLike,
    names: Sequence[str],
    splits: dict[str, str],
    kpt_shape: Sequence[int] | None = None,
    extra: dict[str, Any] | None = None,
) -> None:
    """Write a dataset YAML whose ``path`` is its own folder (``.``) so the set can be moved."""
    data: dict[str, Any] = {"path": ".", **splits, "nc": len(names), "names": list(names)}
    if kpt_shape is not None:
        data["kpt_shape"] = [int(kpt_shape[0]), int(kpt_shape[1])]
    data.update(extra or {})
    atomic_write_text(path, yaml.safe_dump(data, sort_keys=False, allow_unicode=True))
