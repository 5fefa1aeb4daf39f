"""Pascal VOC XML annotations: one file per image with pixel boxes.

The file follows the devkit convention: ``xmin..xmax`` are 1-based, inclusive pixel
indices, so a box covering pixels 0..9 of a row (0-based) is written ``xmin 1, xmax 10``.
In memory (:class:`VocObject`) boxes are continuous pixel edges with the origin at the
image's top-left corner, the convention YOLO and COCO use: ``x0 = xmin - 1``, ``x1 = xmax``.
Non-integer values are written when a box is not on whole pixels, so YOLO -> VOC -> YOLO
is lossless to float rounding. An optional, non-standard ``<keypoints>`` element (``x y v``
per keypoint, continuous pixels) carries pose keypoints; other tools ignore it.

Folder layouts understood: ``DIR/{train,val,test}/*.xml`` (split subfolders),
``DIR/Annotations/*.xml`` + ``DIR/ImageSets/Main/{split}.txt`` (the VOC devkit) and a
flat ``DIR/*.xml`` (one split, ``train``).
"""

from __future__ import annotations

import math
import os
import xml.parsers.expat
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import escape

from vloc_runtime.formats import FormatError, atomic_write_text

from vloc_train.data.formats._common import format_error, raise_first
from vloc_train.data.formats.yolo import SPLITS


@dataclass
class _Node:
    tag: str
    line: int
    children: list[_Node] = field(default_factory=list)
    text: str = ""

    def find(self, tag: str) -> _Node | None:
        return next((child for child in self.children if child.tag == tag), None)

    def find_all(self, tag: str) -> list[_Node]:
        return [child for child in self.children if child.tag == tag]


def _parse_tree(data: bytes) -> _Node:
    """A minimal element tree that remembers line numbers (ElementTree does not)."""
    parser = xml.parsers.expat.ParserCreate()
    stack: list[_Node] = []
    root: list[_Node] = []

    def start(tag: str, _attrs: dict) -> None:
        node = _Node(tag, parser.CurrentLineNumber)
        if stack:
            stack[-1].children.append(node)
        else:
            root.append(node)
        stack.append(node)

    def end(_tag: str) -> None:
        node = stack.pop()
        node.text = node.text.strip()

    def chars(text: str) -> None:
        if stack:
            stack[-1].text += text

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    parser.CharacterDataHandler = chars
    parser.Parse(data, True)
    return root[0]


@dataclass
class VocObject:
    """One object; ``xmin..ymax`` are continuous pixel edges (0-based), not the file's 1-based indices."""

    name: str
    xmin: float
    ymin: float
    xmax: float
    ymax: float
    difficult: int = 0
    truncated: int = 0
    keypoints: list[float] | None = None
    line: int = 0


@dataclass
class VocAnnotation:
    filename: str
    width: int
    height: int
    depth: int = 3
    objects: list[VocObject] = field(default_factory=list)
    path: str | None = None
    folder: str = ""


def parse_voc_xml(path: str | os.PathLike) -> tuple[VocAnnotation | None, list[FormatError]]:
    """Parse one annotation, collecting a FormatError (with line) for every bad object or field."""
    path = Path(path)
    try:
        root = _parse_tree(path.read_bytes())
    except FileNotFoundError:
        return None, [format_error(path, "annotation file not found")]
    except xml.parsers.expat.ExpatError as error:
        return None, [
            format_error(
                path, f"not well-formed XML ({xml.parsers.expat.ErrorString(error.code)})", error.lineno
            )
        ]
    if root.tag != "annotation":
        return None, [format_error(path, f"root element is <{root.tag}>; expected <annotation>", root.line)]
    problems: list[FormatError] = []
    filename_node = root.find("filename")
    if filename_node is None or not filename_node.text:
        problems.append(format_error(path, "missing <filename>", root.line))
    size = root.find("size")
    width = height = 0
    depth = 3
    if size is None:
        problems.append(format_error(path, "missing <size> (width, height, depth)", root.line))
    else:
        values = {}
        for tag in ("width", "height", "depth"):
            node = size.find(tag)
            try:
                values[tag] = int(float(node.text)) if node is not None else None
            except ValueError:
                values[tag] = -1
            if tag != "depth" and (values[tag] is None or values[tag] <= 0):
                problems.append(
                    format_error(
                        path, f"<size><{tag}> must be a positive integer", node.line if node else size.line
                    )
                )
        width, height, depth = values["width"] or 0, values["height"] or 0, values["depth"] or 3
    objects = []
    for obj in root.find_all("object"):
        name_node = obj.find("name")
        box = obj.find("bndbox")
        if name_node is None or not name_node.text:
            problems.append(format_error(path, "<object> without <name>", obj.line))
            continue
        if box is None:
            problems.append(format_error(path, f"<object> {name_node.text!r} without <bndbox>", obj.line))
            continue
        coords = {}
        for tag in ("xmin", "ymin", "xmax", "ymax"):
            node = box.find(tag)
            try:
                coords[tag] = float(node.text) if node is not None else math.nan
            except ValueError:
                coords[tag] = math.nan
        if not all(math.isfinite(v) for v in coords.values()):
            problems.append(format_error(path, "<bndbox> needs numeric xmin, ymin, xmax, ymax", box.line))
            continue
        coords["xmin"] -= 1.0  # 1-based inclusive indices -> continuous edges
        coords["ymin"] -= 1.0
        if coords["xmax"] <= coords["xmin"] or coords["ymax"] <= coords["ymin"]:
            problems.append(format_error(path, f"non-positive box size {coords}", box.line))
            continue
        if (
            width
            and height
            and (
                min(coords["xmin"], coords["ymin"]) < -0.5
                or coords["xmax"] > width + 0.5
                or coords["ymax"] > height + 0.5
            )
        ):
            problems.append(format_error(path, f"box {coords} outside the {width}x{height} image", box.line))
            continue
        keypoints = None
        kp_node = obj.find("keypoints")
        if kp_node is not None and kp_node.text:
            try:
                keypoints = [float(v) for v in kp_node.text.split()]
            except ValueError:
                problems.append(format_error(path, "<keypoints> must hold numbers", kp_node.line))
                continue

        def flag(tag: str, obj: _Node = obj) -> int:
            node = obj.find(tag)
            try:
                return int(float(node.text)) if node is not None and node.text else 0
            except ValueError:
                return 0

        objects.append(
            VocObject(
                name_node.text,
                coords["xmin"],
                coords["ymin"],
                coords["xmax"],
                coords["ymax"],
                flag("difficult"),
                flag("truncated"),
                keypoints,
                obj.line,
            )
        )
    path_node = root.find("path")
    folder_node = root.find("folder")
    annotation = VocAnnotation(
        filename_node.text if filename_node is not None else "", width, height, depth, objects,
        path_node.text if path_node is not None and path_node.text else None, folder_node.text if folder_node is not None else "",
    )  # fmt: skip
    return annotation, problems


def read_voc_xml(path: str | os.PathLike) -> VocAnnotation:
    annotation, problems = parse_voc_xml(path)
    raise_first(problems)
    return annotation


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:.4f}".rstrip("0").rstrip(".")


def format_voc_xml(annotation: VocAnnotation) -> str:
    lines = [
        "<annotation>",
        f"  <folder>{escape(annotation.folder)}</folder>",
        f"  <filename>{escape(annotation.filename)}</filename>",
    ]
    if annotation.path:
        lines.append(f"  <path>{escape(annotation.path)}</path>")
    lines += [
        "  <source><database>vloc</database></source>",
        f"  <size><width>{annotation.width}</width><height>{annotation.height}</height><depth>{annotation.depth}</depth></size>",
        "  <segmented>0</segmented>",
    ]
    for obj in annotation.objects:
        lines += [
            "  <object>",
            f"    <name>{escape(obj.name)}</name>",
            "    <pose>Unspecified</pose>",
            f"    <truncated>{obj.truncated}</truncated>",
            f"    <difficult>{obj.difficult}</difficult>",
            f"    <bndbox><xmin>{_number(obj.xmin + 1)}</xmin><ymin>{_number(obj.ymin + 1)}</ymin>"
            f"<xmax>{_number(obj.xmax)}</xmax><ymax>{_number(obj.ymax)}</ymax></bndbox>",
        ]
        if obj.keypoints:
            lines.append(f"    <keypoints>{' '.join(_number(v) for v in obj.keypoints)}</keypoints>")
        lines.append("  </object>")
    lines.append("</annotation>")
    return "\n".join(lines) + "\n"


def write_voc_xml(path: str | os.PathLike, annotation: VocAnnotation) -> None:
    atomic_write_text(path, format_voc_xml(annotation))


def find_voc_image(
    xml_path: str | os.PathLike, annotation: VocAnnotation, image_dirs: list[Path] | None = None
) -> Path | None:
    """Locate the image of an annotation: ``<path>``, the given folders, or the usual neighbours."""
    xml_path = Path(xml_path)
    candidates: list[Path] = []
    if annotation.path:
        candidates.append(
            Path(annotation.path)
            if Path(annotation.path).is_absolute()
            else xml_path.parent / annotation.path
        )
    for folder in image_dirs or []:
        candidates.append(Path(folder) / annotation.filename)
    candidates.append(xml_path.parent / annotation.filename)
    parts = list(xml_path.parent.parts)
    for index in range(len(parts) - 1, -1, -1):
        if parts[index] in ("voc", "Annotations", "annotations"):
            for replacement in ("images", "JPEGImages"):
                candidates.append(
                    Path(*parts[:index], replacement, *parts[index + 1 :]) / annotation.filename
                )
            break
    return next((c.resolve() for c in candidates if c.is_file()), None)


def voc_splits(directory: str | os.PathLike) -> dict[str, list[Path]]:
    """Split name -> sorted annotation files of a VOC folder (see the module doc for layouts)."""
    directory = Path(directory)
    splits = {
        split: sorted((directory / split).glob("*.xml")) for split in SPLITS if (directory / split).is_dir()
    }
    splits = {k: v for k, v in splits.items() if v}
    if splits:
        return splits
    annotations = directory / "Annotations"
    image_sets = directory / "ImageSets" / "Main"
    if annotations.is_dir():
        if image_sets.is_dir():
            for split in SPLITS:
                listing = image_sets / f"{split}.txt"
                if listing.is_file():
                    ids = [line.split()[0] for line in listing.read_text().splitlines() if line.strip()]
                    splits[split] = [annotations / f"{stem}.xml" for stem in ids]
            if splits:
                return splits
        return {"train": sorted(annotations.glob("*.xml"))}
    flat = sorted(directory.glob("*.xml"))
    return {"train": flat} if flat else {}


def is_voc_folder(directory: str | os.PathLike) -> bool:
    return Path(directory).is_dir() and bool(voc_splits(directory))
