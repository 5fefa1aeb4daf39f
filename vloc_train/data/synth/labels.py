"""Ground-truth labels of a render: marker keypoints and object boxes, with visibility.

A marker or object is labelled only when at least ``min_visible`` (default 2/3) of its
projected area shows in the image: the rest may be outside the frame or hidden under a
person or animal. Visible area = pixels of the object's class inside its projected
outline; total area = the outline's area, outside the frame included. Boxes are the
outline's pixel bounds clipped to the image. Pixel coordinates are OpenCV's (pixel
centres at integers); normalised values are pixel / image size.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from vloc_runtime.formats import CameraModel, Marker

from vloc_train.data.synth import classes as C
from vloc_train.data.synth.render import Render, _densify, project_points, within_model
from vloc_train.data.synth.world import World, WorldObject

MIN_VISIBLE = 2.0 / 3.0

BOX_CLASSES: tuple[int, ...] = (C.CAR, C.PERSON, C.BENCH, C.ANIMAL, C.TREE)
BOX_NAMES: list[str] = [C.CLASS_NAMES[c] for c in BOX_CLASSES]


@dataclass(frozen=True)
class Label:
    """One labelled thing in one image. ``box`` is (x0, y0, x1, y1) in pixels."""

    class_id: int  # world class, or the marker id for markers
    instance: int
    box: tuple[float, float, float, float]
    visible_fraction: float
    keypoints: np.ndarray | None = None  # (5, 3): x, y (pixels), v (0 outside, 1 hidden, 2 visible)

    def yolo_box(self, width: int, height: int) -> tuple[float, float, float, float]:
        x0, y0, x1, y1 = self.box
        return ((x0 + x1) / 2 / width, (y0 + y1) / 2 / height, (x1 - x0) / width, (y1 - y0) / height)


def _outline_visibility(camera: CameraModel, render: Render, outline_world: np.ndarray,
                        class_id: int) -> tuple[float, tuple[float, float, float, float]] | None:
    """(visible fraction, clipped box) of a flat outline, or None when it is behind or beside the camera.

    An outline reaching past the distortion model's field of view is far more than a third
    outside the image, so it is None too.
    """
    if not within_model(camera, render.pose, outline_world).all():
        return None
    pixels, _ = project_points(camera, render.pose, outline_world)
    width, height = camera.image_width, camera.image_height
    x = pixels[:, 0]
    y = pixels[:, 1]
    area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
    if area < 4.0:
        return None
    x0, y0 = max(float(x.min()), 0.0), max(float(y.min()), 0.0)
    x1, y1 = min(float(x.max()), float(width)), min(float(y.max()), float(height))
    if x1 <= x0 or y1 <= y0:
        return None
    c0, r0 = int(np.floor(x0)), int(np.floor(y0))
    c1, r1 = min(width, int(np.ceil(x1)) + 1), min(height, int(np.ceil(y1)) + 1)
    raster = np.zeros((r1 - r0, c1 - c0), np.uint8)
    polygon = np.round((pixels - np.array([c0, r0])) * 16).astype(np.int32)
    cv2.fillPoly(raster, [polygon], 1, lineType=cv2.LINE_8, shift=4)
    visible = int(np.count_nonzero(raster.astype(bool) & (render.classes[r0:r1, c0:c1] == class_id)))
    return min(1.0, visible / area), (x0, y0, x1, y1)


def marker_labels(world: World, camera: CameraModel, render: Render, min_visible: float = MIN_VISIBLE) -> list[Label]:
    """Labels of the markers at least ``min_visible`` visible, with their 5 keypoints."""
    labels = []
    for marker in world.markers:
        result = _outline_visibility(camera, render, _densify(marker.corners_world()), C.MARKER)
        if result is None or result[0] < min_visible:
            continue
        labels.append(Label(marker.id, marker.id, result[1], result[0], marker_keypoints(camera, render, marker)))
    return labels


def marker_keypoints(camera: CameraModel, render: Render, marker: Marker) -> np.ndarray:
    """(5, 3) corners then centre: projected pixel, visibility 2 (seen), 1 (covered) or 0 (outside: 0, 0)."""
    pixels, _ = project_points(camera, render.pose, marker.keypoints_world())
    out = np.zeros((5, 3))
    for index, (u, v) in enumerate(pixels):
        if not (0.0 <= u <= camera.image_width - 1 and 0.0 <= v <= camera.image_height - 1):
            continue
        covered = render.classes[int(round(v)), int(round(u))] in (C.PERSON, C.ANIMAL)
        out[index] = (u, v, 1 if covered else 2)
    return out


def object_labels(world: World, camera: CameraModel, render: Render, min_visible: float = MIN_VISIBLE,
                  box_classes: tuple[int, ...] = BOX_CLASSES) -> list[Label]:
    """Boxes of the static and (this visit's) dynamic objects at least ``min_visible`` visible.

    ``class_id`` of the result is the index into ``box_classes`` (the YOLO class).
    """
    labels = []
    candidates: list[WorldObject] = [o for o in world.static_objects if o.class_id in box_classes]
    candidates += [o for o in render.dynamic_objects if o.class_id in box_classes]
    hit_x, hit_y = render.ground_x[render.hit], render.ground_y[render.hit]
    if hit_x.size == 0:
        return labels
    x_lo, x_hi, y_lo, y_hi = hit_x.min(), hit_x.max(), hit_y.min(), hit_y.max()
    for obj in candidates:
        reach = max(obj.length_m, obj.width_m)
        if not (x_lo - reach <= obj.x <= x_hi + reach and y_lo - reach <= obj.y <= y_hi + reach):
            continue
        result = _outline_visibility(camera, render, obj.footprint(32), obj.class_id)
        if result is None or result[0] < min_visible:
            continue
        labels.append(Label(box_classes.index(obj.class_id), obj.index, result[1], result[0]))
    return labels


def format_yolo_pose(labels: list[Label], width: int, height: int) -> str:
    """YOLO pose lines: ``cls cx cy w h`` then ``x y v`` for 4 corners and the centre (normalised)."""
    lines = []
    for label in labels:
        values = [f"{v:.6f}" for v in label.yolo_box(width, height)]
        for x, y, visibility in label.keypoints:
            values += [f"{x / width:.6f}", f"{y / height:.6f}", str(int(visibility))]
        lines.append(" ".join([str(label.class_id)] + values))
    return "\n".join(lines) + ("\n" if lines else "")


def format_yolo_boxes(labels: list[Label], width: int, height: int) -> str:
    lines = [" ".join([str(label.class_id)] + [f"{v:.6f}" for v in label.yolo_box(width, height)]) for label in labels]
    return "\n".join(lines) + ("\n" if lines else "")


def format_voc(image_name: str, labels: list[Label], names: list[str], width: int, height: int) -> str:
    """Pascal VOC XML (1-based inclusive pixel bounds, as VOC tools expect)."""
    objects = []
    for label in labels:
        x0, y0, x1, y1 = label.box
        objects.append(
            "  <object>\n"
            f"    <name>{names[label.class_id]}</name>\n    <pose>Unspecified</pose>\n"
            f"    <truncated>{int(label.visible_fraction < 0.999)}</truncated>\n    <difficult>0</difficult>\n"
            "    <bndbox>\n"
            f"      <xmin>{int(np.floor(x0)) + 1}</xmin>\n      <ymin>{int(np.floor(y0)) + 1}</ymin>\n"
            f"      <xmax>{min(width, int(np.ceil(x1)))}</xmax>\n      <ymax>{min(height, int(np.ceil(y1)))}</ymax>\n"
            "    </bndbox>\n  </object>\n"
        )
    return (
        "<annotation>\n  <folder>images</folder>\n"
        f"  <filename>{image_name}</filename>\n"
        f"  <size>\n    <width>{width}</width>\n    <height>{height}</height>\n    <depth>3</depth>\n  </size>\n"
        "  <segmented>0</segmented>\n" + "".join(objects) + "</annotation>\n"
    )
