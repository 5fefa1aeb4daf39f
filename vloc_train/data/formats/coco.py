"""COCO object-detection JSON (``images``, ``annotations``, ``categories``).

Boxes are ``[x, y, width, height]`` in pixels from the top-left corner. Keypoints, when a
category has them, are ``[x1, y1, v1, ...]`` in pixels with COCO's visibility (0 not
labelled, 1 occluded, 2 visible). Errors name the file and the offending element
(``annotations[12]``), JSON having no useful line structure.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from vloc_runtime.formats import FormatError, atomic_write_text

from vloc_train.data.formats._common import format_error, raise_first


def parse_coco_json(path: str | os.PathLike) -> tuple[dict[str, Any] | None, list[FormatError]]:
    """Load and check a COCO file; every broken reference or box is one FormatError."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None, [format_error(path, "COCO JSON not found")]
    except (OSError, UnicodeDecodeError) as error:
        return None, [format_error(path, f"cannot read ({error})")]
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        return None, [format_error(path, f"not valid JSON ({error.msg})", error.lineno)]
    if not isinstance(data, dict) or not all(isinstance(data.get(k), list) for k in ("images", "categories")):
        return None, [format_error(path, "expected an object with lists images, annotations and categories")]
    data.setdefault("annotations", [])
    problems: list[FormatError] = []
    images: dict[Any, dict] = {}
    for index, image in enumerate(data["images"]):
        where = f"images[{index}]"
        if not isinstance(image, dict) or "id" not in image or not image.get("file_name"):
            problems.append(format_error(path, f"{where}: needs id and file_name"))
            continue
        if image["id"] in images:
            problems.append(format_error(path, f"{where}: duplicate image id {image['id']}"))
        for key in ("width", "height"):
            if not isinstance(image.get(key), (int, float)) or image[key] <= 0:
                problems.append(
                    format_error(path, f"{where} ({image['file_name']}): {key} must be a positive number")
                )
        images[image["id"]] = image
    categories: dict[Any, dict] = {}
    for index, category in enumerate(data["categories"]):
        if not isinstance(category, dict) or "id" not in category or "name" not in category:
            problems.append(format_error(path, f"categories[{index}]: needs id and name"))
            continue
        if category["id"] in categories:
            problems.append(
                format_error(path, f"categories[{index}]: duplicate category id {category['id']}")
            )
        categories[category["id"]] = category
    seen_ids: set = set()
    for index, annotation in enumerate(data["annotations"]):
        where = f"annotations[{index}]"
        if not isinstance(annotation, dict):
            problems.append(format_error(path, f"{where}: expected an object"))
            continue
        if "id" in annotation:
            if annotation["id"] in seen_ids:
                problems.append(format_error(path, f"{where}: duplicate annotation id {annotation['id']}"))
            seen_ids.add(annotation["id"])
        image = images.get(annotation.get("image_id"))
        if image is None:
            problems.append(
                format_error(path, f"{where}: image_id {annotation.get('image_id')!r} is not in images")
            )
        category = categories.get(annotation.get("category_id"))
        if category is None:
            problems.append(
                format_error(
                    path, f"{where}: category_id {annotation.get('category_id')!r} is not in categories"
                )
            )
        bbox = annotation.get("bbox")
        if not (
            isinstance(bbox, list)
            and len(bbox) == 4
            and all(isinstance(v, (int, float)) and math.isfinite(v) for v in bbox)
        ):
            problems.append(format_error(path, f"{where}: bbox must be [x, y, width, height]"))
            continue
        x, y, w, h = bbox
        if w <= 0 or h <= 0:
            problems.append(format_error(path, f"{where}: non-positive box size {w:g}x{h:g}"))
        elif (
            image is not None
            and isinstance(image.get("width"), (int, float))
            and isinstance(image.get("height"), (int, float))
        ):
            if x < -0.5 or y < -0.5 or x + w > image["width"] + 0.5 or y + h > image["height"] + 0.5:
                problems.append(
                    format_error(
                        path,
                        f"{where}: bbox {bbox} outside the {image['width']}x{image['height']} image {image['file_name']}",
                    )
                )
        keypoints = annotation.get("keypoints")
        if keypoints is not None and category is not None and category.get("keypoints"):
            if not isinstance(keypoints, list) or len(keypoints) != 3 * len(category["keypoints"]):
                problems.append(
                    format_error(
                        path, f"{where}: keypoints must hold 3 x {len(category['keypoints'])} numbers"
                    )
                )
    return data, problems


def read_coco_json(path: str | os.PathLike) -> dict[str, Any]:
    data, problems = parse_coco_json(path)
    raise_first(problems)
    return data


def write_coco_json(path: str | os.PathLike, data: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(data, indent=1))


def looks_like_coco(path: str | os.PathLike) -> bool:
    """A .json whose top level has ``images`` and ``categories`` (checked cheaply on the text)."""
    path = Path(path)
    if path.suffix.lower() != ".json" or not path.is_file():
        return False
    head = path.read_text(errors="replace")[:1_000_000]
    return '"images"' in head and '"categories"' in head


def find_coco_image(
    json_path: str | os.PathLike, file_name: str, image_dirs: list[Path] | None = None
) -> Path | None:
    """An image of a COCO file: given folders, then next to the JSON, ``images/`` and ``../images/``."""
    json_path = Path(json_path)
    if Path(file_name).is_absolute():
        return Path(file_name) if Path(file_name).is_file() else None
    bases = [
        *(image_dirs or []),
        json_path.parent,
        json_path.parent / "images",
        json_path.parent.parent / "images",
    ]
    return next(((base / file_name).resolve() for base in bases if (base / file_name).is_file()), None)
