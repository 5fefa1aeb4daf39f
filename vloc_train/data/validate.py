"""Check a dataset before anything trains on it, and report every problem at once.

:func:`validate` understands a pairs CSV, a YOLO or segmentation dataset YAML, a COCO
JSON, a VOC folder (or one annotation file), and a folder holding any of those. Every
image is decoded in full (truncation included), every label line parsed, every mask's
values and size compared with its classes and image. Errors make ``report.ok`` false;
warnings (duplicate label rows, empty splits, pairs shared between splits) do not.
"""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from vloc_runtime.formats import FormatError, atomic_write_text, read_camera_yaml, read_markers_csv, read_tum
from vloc_runtime.images import list_images
from vloc_runtime.progress import progress as show_progress

from vloc_train.data.formats._common import error_detail
from vloc_train.data.formats.coco import find_coco_image, looks_like_coco, parse_coco_json
from vloc_train.data.formats.images import decode_image
from vloc_train.data.formats.masks import (
    SegmentationDataset,
    looks_like_segmentation_yaml,
    read_segmentation_dataset,
)
from vloc_train.data.formats.pairs import PAIR_COLUMNS, parse_pairs_csv
from vloc_train.data.formats.voc import find_voc_image, is_voc_folder, parse_voc_xml, voc_splits
from vloc_train.data.formats.yolo import (
    IMAGE_SUFFIXES,
    SPLITS,
    YoloDataset,
    label_path_for,
    load_yaml_mapping,
    parse_yolo_labels,
    read_yolo_dataset,
)

# Normalised slack before a keypoint counts as outside its box (about 1 px at 640 px).
KEYPOINT_BOX_MARGIN = 2e-3
CACHE_NAME = ".vloc_validate_cache.json"
CACHE_VERSION = 1
# A folder's dataset description goes by one of these names (ultralytics uses data.yaml).
DATASET_YAML_NAMES = ("dataset", "data")
# Below this many files a progress bar is more noise than help.
PROGRESS_MIN_ITEMS = 200


@dataclass(frozen=True)
class Problem:
    file: str
    line: int | None
    message: str
    severity: str = "error"

    def __str__(self) -> str:
        where = f"{self.file}:{self.line}" if self.line is not None else self.file
        return f"{where}: {self.severity}: {self.message}"

    @classmethod
    def from_error(cls, error: FormatError, severity: str = "error") -> Problem:
        return cls(error.path, error.line, error_detail(error), severity)


@dataclass
class ValidationReport:
    """``problems`` are errors (any one fails the set); ``warnings`` are advice."""

    path: Path
    kinds: list[str] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    warnings: list[Problem] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, problem: Problem) -> None:
        (self.warnings if problem.severity == "warning" else self.problems).append(problem)

    def count(self, key: str, amount: int = 1) -> None:
        self.counts[key] = self.counts.get(key, 0) + amount

    def format_report(self, max_lines: int | None = None) -> str:
        counted = ", ".join(f"{value} {key}" for key, value in self.counts.items())
        verdict = "OK" if self.ok else f"FAILED with {len(self.problems)} error(s)"
        lines = [f"{self.path} ({' + '.join(self.kinds) or 'unknown'}): {counted or 'nothing checked'}"]
        entries = [*self.problems, *self.warnings]
        shown = entries if max_lines is None else entries[:max_lines]
        lines += [f"  {_display(p)}" for p in shown]
        if len(shown) < len(entries):
            lines.append(f"  ... and {len(entries) - len(shown)} more")
        lines.append(f"{verdict}" + (f", {len(self.warnings)} warning(s)" if self.warnings else ""))
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        def rows(items: list[Problem]) -> list[dict[str, Any]]:
            return [{"file": p.file, "line": p.line, "message": p.message} for p in items]

        return {
            "path": str(self.path),
            "kinds": self.kinds,
            "ok": self.ok,
            "counts": self.counts,
            "errors": rows(self.problems),
            "warnings": rows(self.warnings),
        }


class DatasetValidationError(FormatError):
    """Raised by :func:`require_valid`; its message starts with the first problem, then the report."""


# The name the training spine looks for (vloc_train.run.errors).
ValidationError = DatasetValidationError


def _display(problem: Problem) -> str:
    path = problem.file
    try:
        relative = os.path.relpath(path)
        if not relative.startswith(".."):
            path = relative
    except ValueError:
        pass
    where = f"{path}:{problem.line}" if problem.line is not None else path
    return f"{where}: {problem.severity}: {problem.message}"


class _ImageChecks:
    """Decodes each image once per run, and remembers good images across runs.

    The persistent cache (``.vloc_validate_cache.json`` in the dataset folder) maps an
    image's path to its size, modification time and shape (and, for masks, the values it
    holds); an image whose size or mtime changed is decoded again. Only good results are
    kept, so a broken file is re-examined every time.
    """

    def __init__(self, cache_file: Path | None = None) -> None:
        self._results: dict[Path, tuple[tuple[int, ...] | None, str | None]] = {}
        self._lock = threading.Lock()
        self._cache_file = cache_file
        self._stored: dict[str, list] = {}
        self._dirty = False
        if cache_file is not None and cache_file.is_file():
            try:
                data = json.loads(cache_file.read_text())
                if data.get("version") == CACHE_VERSION and isinstance(data.get("images"), dict):
                    self._stored = data["images"]
            except (OSError, ValueError):
                self._stored = {}

    def _cached(self, path: Path, want_values: bool) -> tuple[os.stat_result | None, list | None]:
        try:
            stat = path.stat()
        except OSError:
            return None, None
        entry = self._stored.get(str(path))
        if (
            entry
            and entry[0] == stat.st_size
            and entry[1] == stat.st_mtime_ns
            and (not want_values or entry[3] is not None)
        ):
            return stat, entry
        return stat, None

    def _remember(
        self, path: Path, stat: os.stat_result | None, shape: tuple[int, ...], values: list[int] | None
    ) -> None:
        if stat is None or self._cache_file is None:
            return
        with self._lock:
            self._stored[str(path)] = [stat.st_size, stat.st_mtime_ns, list(shape), values]
            self._dirty = True

    def check(self, path: Path) -> tuple[tuple[int, ...] | None, str | None]:
        """(shape, None) for a good image, (None, reason) for a bad one."""
        with self._lock:
            if path in self._results:
                return self._results[path]
        stat, entry = self._cached(path, want_values=False)
        if entry is not None:
            result: tuple[tuple[int, ...] | None, str | None] = (tuple(entry[2]), None)
        else:
            image, problem = decode_image(path, cv2.IMREAD_UNCHANGED)
            result = (image.shape if image is not None else None, problem)
            if image is not None:
                self._remember(path, stat, image.shape, None)
        with self._lock:
            self._results[path] = result
        return result

    def mask_values(self, path: Path) -> tuple[tuple[int, ...] | None, np.ndarray | None, str | None]:
        """(shape, distinct values, None) of a single-channel mask, or (shape, None, reason)."""
        stat, entry = self._cached(path, want_values=True)
        if entry is not None:
            return tuple(entry[2]), np.asarray(entry[3], dtype=np.int64), None
        mask, problem = decode_image(path, cv2.IMREAD_UNCHANGED)
        if problem:
            return None, None, problem
        if mask.ndim != 2:
            return mask.shape, None, f"mask has {mask.shape[2]} channels; expected one channel of class ids"
        values = np.flatnonzero(np.bincount(mask.ravel(), minlength=1))
        self._remember(path, stat, mask.shape, values.tolist())
        return mask.shape, values, None

    def save(self) -> None:
        if self._cache_file is None or not self._dirty:
            return
        try:
            atomic_write_text(
                self._cache_file, json.dumps({"version": CACHE_VERSION, "images": self._stored})
            )
        except OSError:
            pass  # a read-only dataset folder simply goes without a cache


def _run(jobs: list[Callable[[], list[Problem]]], description: str, progress: bool) -> list[Problem]:
    """Run independent checks on a few threads (decoders release the GIL); results keep job order."""
    if not jobs:
        return []
    workers = max(1, min(4, os.cpu_count() or 1))
    results: list[list[Problem]] = []
    with ThreadPoolExecutor(workers) as pool:
        mapped = pool.map(lambda job: job(), jobs)
        for result in show_progress(mapped, description, total=len(jobs), minimum=PROGRESS_MIN_ITEMS, enabled=progress):
            results.append(result)
    return [problem for result in results for problem in result]


# --------------------------------------------------------------------------- pairs
def validate_pairs_csv(
    path: Path, report: ValidationReport, images: _ImageChecks, progress: bool = True
) -> set[frozenset]:
    """Check one pairs CSV; returns its unordered pairs for cross-split checks."""
    records, problems = parse_pairs_csv(path)
    for error in problems:
        report.add(Problem.from_error(error))
    report.count("pairs", len(records))
    first_line: dict[frozenset, int] = {}
    references: dict[Path, tuple[int, str]] = {}
    for record in records:
        key = frozenset((record.image_a, record.image_b))
        if record.image_a == record.image_b:
            report.add(
                Problem(
                    str(path),
                    record.line,
                    f"image_a and image_b are the same file {record.image_a.name}",
                    "warning",
                )
            )
        if key in first_line:
            report.add(
                Problem(
                    str(path),
                    record.line,
                    f"duplicate pair {record.image_a.name} / {record.image_b.name} (first at line {first_line[key]})",
                )
            )
        else:
            first_line[key] = record.line
        for column, image in (("image_a", record.image_a), ("image_b", record.image_b)):
            references.setdefault(image, (record.line, column))
    labels = [record.label for record in records]
    if records and (sum(labels) == 0 or sum(labels) == len(labels)):
        report.add(
            Problem(
                str(path),
                None,
                f"all {len(labels)} pairs have label {labels[0]}; a pairs set needs positives and negatives",
                "warning",
            )
        )

    def check(image: Path, line: int, column: str) -> list[Problem]:
        if not image.is_file():
            return [Problem(str(path), line, f"field {column}: image {image} does not exist")]
        _, reason = images.check(image)
        return [Problem(str(image), None, f"{reason} (referenced by {path.name}:{line})")] if reason else []

    jobs = [lambda i=image, r=ref: check(i, *r) for image, ref in references.items()]
    for problem in _run(jobs, f"checking images of {path.name}", progress):
        report.add(problem)
    report.count("images", len(references))
    return set(first_line)


def _is_pairs_csv(path: Path) -> bool:
    try:
        with path.open(encoding="utf-8-sig") as handle:
            header = handle.readline()
    except (OSError, UnicodeDecodeError):
        return False
    return all(column in [c.strip() for c in header.split(",")] for column in PAIR_COLUMNS)


# --------------------------------------------------------------------------- YOLO
def _orphans(folder: Path, expected: set[Path], suffixes: Iterable[str]) -> list[Path]:
    if not folder.is_dir():
        return []
    suffixes = tuple(suffixes)
    return sorted(
        p for p in folder.rglob("*") if p.suffix.lower() in suffixes and p.resolve() not in expected
    )


def validate_yolo(
    yaml_path: Path, report: ValidationReport, images: _ImageChecks, progress: bool = True
) -> None:
    dataset: YoloDataset = read_yolo_dataset(yaml_path)
    images_by_split: dict[str, list[Path]] = {}
    for split in dataset.splits:
        split_images = dataset.images(split)
        images_by_split[split] = split_images
        if not split_images:
            missing = [str(s) for s in dataset.splits[split] if not s.exists()]
            message = f"split {split!r} has no images" + (
                f" ({', '.join(missing)} does not exist)" if missing else ""
            )
            report.add(Problem(str(yaml_path), None, message, "warning" if split == "test" else "error"))
            continue
        report.count("images", len(split_images))

        def check(image: Path) -> list[Problem]:
            found: list[Problem] = []
            if not image.is_file():
                return [Problem(str(image), None, "image listed in the split does not exist")]
            _, reason = images.check(image)
            if reason:
                found.append(Problem(str(image), None, reason))
            label = label_path_for(image)
            if not label.is_file():
                found.append(
                    Problem(
                        str(label),
                        None,
                        f"missing label file for image {image.name} (an image without objects needs an empty file)",
                    )
                )
                return found
            rows, errors = parse_yolo_labels(label, dataset.nc, dataset.kpt_shape)
            found += [Problem.from_error(error) for error in errors]
            if dataset.kpt_shape and len(rows):
                found += _keypoints_outside_boxes(label, rows, dataset.kpt_shape)
            unique = np.unique(rows, axis=0) if len(rows) else rows
            if len(unique) < len(rows):
                found.append(
                    Problem(str(label), None, f"{len(rows) - len(unique)} duplicate label row(s)", "warning")
                )
            return found

        for problem in _run(
            [lambda i=image: check(i) for image in split_images], f"checking {split}", progress
        ):
            report.add(problem)
        report.count("labels", len(split_images))
        expected = {label_path_for(image).resolve() for image in split_images}
        for source in dataset.splits[split]:
            if source.is_dir() and "images" in source.parts:
                for orphan in _orphans(label_path_for(source / "x.png").parent, expected, (".txt",)):
                    report.add(Problem(str(orphan), None, "label file without an image"))
    validate_side_files(dataset.root, images_by_split, report, images)


def _keypoints_outside_boxes(label: Path, rows: np.ndarray, kpt_shape: tuple[int, int]) -> list[Problem]:
    """A labelled keypoint well outside its own box usually means swapped or shifted labels."""
    count, dim = kpt_shape
    points = rows[:, 5:].reshape(len(rows), count, dim)
    labelled = points[..., 2] > 0 if dim == 3 else np.ones(points.shape[:2], bool)
    half_w, half_h = rows[:, 3:4] / 2 + KEYPOINT_BOX_MARGIN, rows[:, 4:5] / 2 + KEYPOINT_BOX_MARGIN
    outside = labelled & (
        (np.abs(points[..., 0] - rows[:, 1:2]) > half_w) | (np.abs(points[..., 1] - rows[:, 2:3]) > half_h)
    )
    if not outside.any():
        return []
    objects = np.flatnonzero(outside.any(axis=1))
    first = rows[objects[0]]
    message = (f"{len(objects)} object(s) with labelled keypoints outside their box "
               f"(first: class {int(first[0])} at cx={first[1]:.4f} cy={first[2]:.4f})")  # fmt: skip
    return [Problem(str(label), None, message, "warning")]


# --------------------------------------------------------------------------- segmentation
def validate_segmentation(
    yaml_path: Path, report: ValidationReport, images: _ImageChecks, progress: bool = True
) -> None:
    dataset: SegmentationDataset = read_segmentation_dataset(yaml_path)
    allowed = np.zeros(65536, dtype=bool)
    allowed[: dataset.nc] = True
    if dataset.ignore_index is not None:
        allowed[dataset.ignore_index] = True
    allowed_text = f"0..{dataset.nc - 1}" + (
        f" or ignore_index {dataset.ignore_index}" if dataset.ignore_index is not None else ""
    )
    images_by_split: dict[str, list[Path]] = {}
    for split in dataset.splits:
        split_images = dataset.images(split)
        images_by_split[split] = split_images
        if not split_images:
            report.add(
                Problem(
                    str(yaml_path),
                    None,
                    f"split {split!r} has no images",
                    "warning" if split == "test" else "error",
                )
            )
            continue
        report.count("images", len(split_images))

        def check(image: Path) -> list[Problem]:
            found: list[Problem] = []
            shape, reason = images.check(image)
            if reason:
                found.append(Problem(str(image), None, reason))
            mask_path = dataset.mask_path_for(image)
            if not mask_path.is_file():
                found.append(Problem(str(mask_path), None, f"missing mask for image {image.name}"))
            else:
                mask_shape, values, reason = images.mask_values(mask_path)
                if reason:
                    found.append(Problem(str(mask_path), None, reason))
                else:
                    bad = values[~allowed[values]]
                    if len(bad):
                        found.append(
                            Problem(
                                str(mask_path),
                                None,
                                f"mask values {bad[:10].tolist()} outside the class list (allowed {allowed_text})",
                            )
                        )
                    if shape is not None and shape[:2] != mask_shape[:2]:
                        found.append(
                            Problem(
                                str(mask_path),
                                None,
                                f"mask is {mask_shape[1]}x{mask_shape[0]} but image {image.name} is {shape[1]}x{shape[0]}",
                            )
                        )
            depth_path = dataset.depth_path_for(image)
            if depth_path.parent.is_dir():
                if not depth_path.is_file():
                    found.append(Problem(str(depth_path), None, f"missing depth map for image {image.name}"))
                else:
                    depth_shape, reason = images.check(depth_path)
                    if reason:
                        found.append(Problem(str(depth_path), None, reason))
                    elif shape is not None and depth_shape[:2] != shape[:2]:
                        found.append(
                            Problem(
                                str(depth_path),
                                None,
                                f"depth map size {depth_shape[1]}x{depth_shape[0]} differs from image {shape[1]}x{shape[0]}",
                            )
                        )
            if dataset.box_names:
                label = label_path_for(image)
                if label.is_file():
                    _, errors = parse_yolo_labels(label, len(dataset.box_names))
                    found += [Problem.from_error(error) for error in errors]
            return found

        for problem in _run(
            [lambda i=image: check(i) for image in split_images], f"checking {split}", progress
        ):
            report.add(problem)
        report.count("masks", len(split_images))
        expected = {dataset.mask_path_for(image).resolve() for image in split_images}
        for source in dataset.splits[split]:
            if source.is_dir() and "images" in source.parts:
                for orphan in _orphans(dataset.mask_path_for(source / "x.png").parent, expected, (".png",)):
                    report.add(Problem(str(orphan), None, "mask without an image"))
    validate_side_files(dataset.root, images_by_split, report, images)


# --------------------------------------------------------------------------- side files, sequences
def validate_side_files(
    root: Path, images_by_split: dict[str, list[Path]], report: ValidationReport, images: _ImageChecks
) -> None:
    """``camera.yaml``, ``markers.csv`` and ``poses/<split>.txt`` beside a dataset, when present.

    PnP needs all three to agree with the images: the camera size with every image's size,
    and one TUM pose per image in sorted file-name order (frame index as timestamp).
    """
    camera_path = root / "camera.yaml"
    if camera_path.is_file():
        try:
            camera = read_camera_yaml(camera_path)
        except FormatError as error:
            report.add(Problem.from_error(error))
        else:
            wrong = [
                (image, shape)
                for split_images in images_by_split.values()
                for image in split_images
                for shape, _ in [images.check(image)]
                if shape is not None and shape[:2] != (camera.image_height, camera.image_width)
            ]
            if wrong:
                image, shape = wrong[0]
                message = (f"{len(wrong)} image(s) differ from the camera's {camera.image_width}x{camera.image_height}, "
                           f"e.g. {image.name} is {shape[1]}x{shape[0]}")  # fmt: skip
                report.add(Problem(str(camera_path), None, message))
    markers_path = root / "markers.csv"
    if markers_path.is_file():
        try:
            read_markers_csv(markers_path)
        except FormatError as error:
            report.add(Problem.from_error(error))
    for split, split_images in images_by_split.items():
        poses_path = root / "poses" / f"{split}.txt"
        if poses_path.is_file():
            _check_poses(poses_path, len(split_images), report)


def _check_poses(poses_path: Path, image_count: int, report: ValidationReport) -> None:
    try:
        trajectory = read_tum(poses_path)
    except FormatError as error:
        report.add(Problem.from_error(error))
        return
    report.count("poses", len(trajectory))
    if len(trajectory) != image_count:
        report.add(
            Problem(
                str(poses_path),
                None,
                f"{len(trajectory)} poses for {image_count} images; expected one pose per image",
            )
        )


def find_sequences(path: Path, max_depth: int = 3) -> list[Path]:
    """Folders holding ``images/`` and ``poses.txt`` (flight passes), up to ``max_depth`` below ``path``."""
    found = []
    for depth in range(max_depth + 1):
        for poses in sorted(path.glob("/".join(["*"] * depth + ["poses.txt"]))):
            if (poses.parent / "images").is_dir():
                found.append(poses.parent)
    return found


def validate_sequence(
    folder: Path, report: ValidationReport, images: _ImageChecks, progress: bool = True
) -> list[Path]:
    """An image sequence with TUM poses: every image decodes, one pose per image."""
    sequence = list_images(folder / "images", required=False)
    report.count("images", len(sequence))
    if not sequence:
        report.add(Problem(str(folder / "images"), None, "no images in the sequence"))
    _check_poses(folder / "poses.txt", len(sequence), report)

    def check(image: Path) -> list[Problem]:
        _, reason = images.check(image)
        return [Problem(str(image), None, reason)] if reason else []

    for problem in _run([lambda i=i: check(i) for i in sequence], f"checking {folder.name}", progress):
        report.add(problem)
    return sequence


# --------------------------------------------------------------------------- COCO / VOC
def validate_coco(
    json_path: Path,
    report: ValidationReport,
    images: _ImageChecks,
    progress: bool = True,
    image_dirs: list[Path] | None = None,
) -> None:
    data, problems = parse_coco_json(json_path)
    for error in problems:
        report.add(Problem.from_error(error))
    if data is None:
        return
    report.count("images", len(data["images"]))
    report.count("annotations", len(data["annotations"]))

    def check(index: int, entry: dict) -> list[Problem]:
        if not isinstance(entry, dict) or not entry.get("file_name"):
            return []
        image = find_coco_image(json_path, entry["file_name"], image_dirs)
        if image is None:
            return [
                Problem(str(json_path), None, f"images[{index}]: image file {entry['file_name']} not found")
            ]
        shape, reason = images.check(image)
        if reason:
            return [Problem(str(image), None, reason)]
        if (entry.get("width"), entry.get("height")) != (shape[1], shape[0]):
            return [
                Problem(
                    str(json_path),
                    None,
                    f"images[{index}]: declared {entry.get('width')}x{entry.get('height')} but {image.name} is {shape[1]}x{shape[0]}",
                )
            ]
        return []

    jobs = [lambda i=i, e=e: check(i, e) for i, e in enumerate(data["images"])]
    for problem in _run(jobs, f"checking images of {json_path.name}", progress):
        report.add(problem)


def _voc_class_names(directory: Path) -> list[str] | None:
    for candidate in (directory / "classes.txt", directory.parent / "classes.txt"):
        if candidate.is_file():
            return [line.strip() for line in candidate.read_text().splitlines() if line.strip()]
    return None


def validate_voc(
    path: Path,
    report: ValidationReport,
    images: _ImageChecks,
    progress: bool = True,
    image_dirs: list[Path] | None = None,
) -> None:
    if path.is_file():
        files, names = [path], _voc_class_names(path.parent)
    else:
        files = [f for split_files in voc_splits(path).values() for f in split_files]
        names = _voc_class_names(path)
    report.count("annotations", len(files))

    def check(xml_path: Path) -> list[Problem]:
        if not xml_path.is_file():
            return [Problem(str(xml_path), None, "annotation listed in ImageSets does not exist")]
        annotation, errors = parse_voc_xml(xml_path)
        found = [Problem.from_error(error) for error in errors]
        if annotation is None:
            return found
        if names is not None:
            for obj in annotation.objects:
                if obj.name not in names:
                    found.append(
                        Problem(str(xml_path), obj.line, f"class {obj.name!r} is not in classes.txt")
                    )
        image = find_voc_image(xml_path, annotation, image_dirs)
        if image is None:
            found.append(
                Problem(
                    str(xml_path),
                    None,
                    f"image {annotation.filename} not found (looked at <path>, next to the XML and in images/ or JPEGImages/)",
                )
            )
            return found
        shape, reason = images.check(image)
        if reason:
            found.append(Problem(str(image), None, reason))
        elif annotation.width and (annotation.width, annotation.height) != (shape[1], shape[0]):
            found.append(
                Problem(
                    str(xml_path),
                    None,
                    f"<size> says {annotation.width}x{annotation.height} but {image.name} is {shape[1]}x{shape[0]}",
                )
            )
        return found

    for problem in _run([lambda f=f: check(f) for f in files], f"checking {path.name}", progress):
        report.add(problem)


# --------------------------------------------------------------------------- entry points
def _dataset_yaml_kind(path: Path) -> str | None:
    """'segmentation' or 'yolo' for a dataset YAML; None for other YAML (generation parameters)."""
    data = load_yaml_mapping(path)
    if "names" not in data or not (
        any(split in data for split in SPLITS) or (path.parent / "images").is_dir()
    ):
        return None
    return "segmentation" if looks_like_segmentation_yaml(data) else "yolo"


def _pairs_listed_in_yaml(path: Path) -> list[Path]:
    """The CSVs a pairs dataset YAML names as its splits (``train: train.csv``...)."""
    data = load_yaml_mapping(path)
    listed = [data.get(split) for split in SPLITS]
    files = [path.parent / str(v) for v in listed if isinstance(v, str) and v.lower().endswith(".csv")]
    return [f for f in files if f.is_file()] if files else []


def detect_targets(path: Path) -> list[tuple[str, Path]]:
    """What to validate at ``path``: a list of (kind, file or folder)."""
    if path.is_file():
        suffix = path.suffix.lower()
        if suffix == ".csv":
            return [("pairs", path)]
        if suffix in (".yaml", ".yml"):
            pair_files = _pairs_listed_in_yaml(path)
            if pair_files:
                return [("pairs", csv_path) for csv_path in pair_files]
            kind = _dataset_yaml_kind(path)
            if kind is None:
                raise FormatError(
                    path, "not a dataset YAML: expected names and at least one of train, val, test"
                )
            return [(kind, path)]
        if suffix == ".json":
            return [("coco", path)]
        if suffix == ".xml":
            return [("voc", path)]
        if suffix in IMAGE_SUFFIXES:
            return [("image", path)]
        raise FormatError(
            path, "unknown dataset file; expected a pairs .csv, a dataset .yaml, a COCO .json or a VOC .xml"
        )
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no such file or folder")
    targets: list[tuple[str, Path]] = []
    for candidate in sorted(path.glob("*.y*ml")):
        try:
            kind = _dataset_yaml_kind(candidate)
        except FormatError:
            # camera.yaml (OpenCV FileStorage) and other side files are not datasets; a
            # broken dataset description, though, must be reported.
            if candidate.stem in DATASET_YAML_NAMES:
                raise
            continue
        if kind is not None:
            targets.append((kind, candidate))
    targets += [("pairs", csv_path) for csv_path in sorted(path.glob("*.csv")) if _is_pairs_csv(csv_path)]
    targets += [
        ("coco", json_path) for json_path in sorted(path.glob("*.json")) if looks_like_coco(json_path)
    ]
    for folder in (path / "voc", path / "Annotations", path):
        if folder.is_dir() and is_voc_folder(folder) and not (folder == path and targets):
            targets.append(("voc", path if folder.name == "Annotations" else folder))
            break
    if not any(kind in ("yolo", "segmentation") for kind, _ in targets):
        targets += [("sequence", folder) for folder in find_sequences(path)]
    if not targets:
        raise FormatError(
            path,
            "no dataset found: expected a pairs CSV, a dataset YAML (YOLO or segmentation), a COCO JSON, VOC XML files "
            "or image sequences (images/ + poses.txt)",
        )
    return targets


def validate(
    path: str | os.PathLike,
    progress: bool = True,
    image_dirs: list[str | os.PathLike] | None = None,
    cache: bool = True,
) -> ValidationReport:
    """Validate the dataset at ``path`` (see the module doc); never raises for bad data.

    With ``cache``, images found good are remembered in ``.vloc_validate_cache.json`` in
    the dataset folder (by size and mtime), so validating again before each training
    run decodes only what changed.
    """
    path = Path(path)
    report = ValidationReport(path)
    cache_dir = path if path.is_dir() else path.parent
    images = _ImageChecks(cache_dir.resolve() / CACHE_NAME if cache and cache_dir.is_dir() else None)
    extra_dirs = [Path(d) for d in image_dirs or []]
    try:
        targets = detect_targets(path)
    except (FormatError, FileNotFoundError) as error:
        report.add(
            Problem.from_error(error)
            if isinstance(error, FormatError)
            else Problem(str(path), None, "no such file or folder")
        )
        return report
    pairs_by_file: dict[Path, set] = {}
    sequences: dict[str, list[Path]] = {}
    for kind, target in targets:
        if kind not in report.kinds:
            report.kinds.append(kind)
        try:
            if kind == "pairs":
                pairs_by_file[target] = validate_pairs_csv(target, report, images, progress)
            elif kind == "yolo":
                validate_yolo(target, report, images, progress)
            elif kind == "segmentation":
                validate_segmentation(target, report, images, progress)
            elif kind == "coco":
                validate_coco(target, report, images, progress, extra_dirs)
            elif kind == "voc":
                validate_voc(target, report, images, progress, extra_dirs)
            elif kind == "sequence":
                sequences[target.relative_to(path).as_posix() if path.is_dir() else target.name] = (
                    validate_sequence(target, report, images, progress)
                )
            elif kind == "image":
                _, reason = images.check(target)
                report.count("images")
                if reason:
                    report.add(Problem(str(target), None, reason))
        except FormatError as error:
            report.add(Problem.from_error(error))
    if sequences:
        validate_side_files(path, sequences, report, images)
    files = sorted(pairs_by_file)
    for index, first in enumerate(files):
        for second in files[index + 1 :]:
            shared = pairs_by_file[first] & pairs_by_file[second]
            if shared:
                report.add(
                    Problem(
                        str(second),
                        None,
                        f"{len(shared)} pair(s) also appear in {first.name} (leak between splits)",
                        "warning",
                    )
                )
    images.save()
    return report


def require_valid(path: str | os.PathLike, progress: bool = True, cache: bool = True) -> ValidationReport:
    """Validate and raise :class:`DatasetValidationError` (carrying the whole report) on any error."""
    report = validate(path, progress, cache=cache)
    if not report.ok:
        first = report.problems[0]
        raise DatasetValidationError(first.file, f"{first.message}\n{report.format_report()}", first.line)
    return report
