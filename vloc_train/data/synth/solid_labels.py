"""Object boxes of a render of a world with 3-D solids (the flat world's are in ``labels.py``).

A standing car, bench or tree is labelled by its silhouette: the union of its solids'
projected outlines (the convex hull of ``cv2.projectPoints`` of points on each solid's
surface; each solid is convex), rasterised on a canvas that reaches past the image, so a
part outside the frame counts as unseen. Visible fraction = pixels that show one of its
solids / pixels of the silhouette; the box is the silhouette's bounds clipped to the
image. People and animals lie flat on the ground as in the flat world and keep
``labels.py``'s outline rule, which already counts a solid in front of them as cover.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from vloc_runtime.formats import CameraModel

from vloc_train.data.synth.labels import BOX_CLASSES, MIN_VISIBLE, Label, _outline_visibility
from vloc_train.data.synth.render import Render, possibly_in_view, project_points, within_model
from vloc_train.data.synth.structures import (
    BOX,
    CYLINDER,
    Structures,
    fibonacci_ellipsoid,
    solid_to_world,
    structures_of,
)
from vloc_train.data.synth.world import World


def solid_object_labels(world: World, camera: CameraModel, render: Render, min_visible: float = MIN_VISIBLE,
                        box_classes: tuple[int, ...] = BOX_CLASSES) -> list[Label]:
    """Boxes of the standing static objects and this visit's flat dynamic ones, at least ``min_visible`` visible.

    ``class_id`` of a result is the index into ``box_classes`` (the YOLO class), ``instance``
    the object's ``WorldObject.index``: the same contract as ``labels.object_labels``.
    """
    solids = structures_of(world)
    if render.solid is None:
        raise ValueError("the render has no solid buffer: render the world built with structures=True")
    labels: list[Label] = []
    seen = np.unique(render.solid[render.solid >= 0])
    objects = sorted({int(solids.object_index[i]) for i in seen if solids.object_index[i] >= 0})
    for object_index in objects:
        obj = world.static_objects[object_index]
        if obj.class_id not in box_classes:
            continue
        parts = np.flatnonzero(solids.object_index == object_index)
        result = _silhouette_visibility(solids, parts, camera, render)
        if result is None or result[0] < min_visible:
            continue
        labels.append(Label(box_classes.index(obj.class_id), obj.index, result[1], result[0]))
    dynamic = [o for o in render.dynamic_objects if o.class_id in box_classes]
    near = possibly_in_view(camera, render.pose, [(o.x, o.y) for o in dynamic],
                            [0.5 * math.hypot(o.length_m, o.width_m) for o in dynamic])
    for obj, keep in zip(dynamic, near):
        if not keep:
            continue
        result = _outline_visibility(camera, render, obj.footprint(32), obj.class_id)
        if result is None or result[0] < min_visible:
            continue
        labels.append(Label(box_classes.index(obj.class_id), obj.index, result[1], result[0]))
    return labels


def _silhouette_visibility(solids: Structures, parts: np.ndarray, camera: CameraModel, render: Render
                           ) -> tuple[float, tuple[float, float, float, float]] | None:
    """(visible fraction, clipped box) of the union of ``parts``, or None if it reaches behind the camera."""
    hulls = []
    for index in parts:
        surface = _outline_points(solids, int(index))
        if not within_model(camera, render.pose, surface).all():
            return None  # reaching past the lens model's field of view: far more than a third unseen
        pixels, _ = project_points(camera, render.pose, surface)
        hulls.append(cv2.convexHull(pixels.astype(np.float32)).reshape(-1, 2).astype(np.float64))
    width, height = camera.image_width, camera.image_height
    every = np.vstack(hulls)
    x0, y0 = np.floor(every.min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(every.max(axis=0)).astype(int) + 2
    # A canvas of at most three image sizes a side around the image is plenty: larger
    # silhouettes are far less than two thirds inside.
    x0, y0 = max(x0, -width), max(y0, -height)
    x1, y1 = min(x1, 2 * width), min(y1, 2 * height)
    if x1 <= x0 or y1 <= y0:
        return None
    canvas = np.zeros((y1 - y0, x1 - x0), np.uint8)
    for hull in hulls:
        polygon = np.round((hull - np.array([x0, y0])) * 16).astype(np.int32)
        cv2.fillPoly(canvas, [polygon], 1, lineType=cv2.LINE_8, shift=4)
    area = int(np.count_nonzero(canvas))
    if area < 4:
        return None
    c0, r0, c1, r1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    if c1 <= c0 or r1 <= r0:
        return None
    visible = int(np.count_nonzero(np.isin(render.solid[r0:r1, c0:c1], parts)))
    rows, cols = np.nonzero(canvas)
    bx0, by0 = max(float(cols.min() + x0) - 0.5, 0.0), max(float(rows.min() + y0) - 0.5, 0.0)
    bx1, by1 = min(float(cols.max() + x0) + 0.5, float(width)), min(float(rows.max() + y0) + 0.5, float(height))
    if bx1 <= bx0 or by1 <= by0:
        return None
    return min(1.0, visible / area), (bx0, by0, bx1, by1)


def _outline_points(solids: Structures, index: int, per_edge: int = 8) -> np.ndarray:
    """World points whose projections' convex hull is the solid's silhouette (edges densified for distortion)."""
    a, b, c = solids.half[index]
    kind = int(solids.kind[index])
    if kind == BOX:
        corners = np.array([[sx * a, sy * b, sz * c] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]
        t = np.linspace(0.0, 1.0, per_edge, endpoint=False)[:, None]
        local = np.vstack([corners[i] + (corners[j] - corners[i]) * t for i, j in edges] + [corners])
    elif kind == CYLINDER:
        angles = np.linspace(0.0, 2 * math.pi, 32, endpoint=False)
        ring = np.column_stack([a * np.cos(angles), a * np.sin(angles)])
        local = np.vstack([np.column_stack([ring, np.full(len(ring), z)]) for z in np.linspace(-c, c, 4)])
    else:
        local = fibonacci_ellipsoid(a, b, c, 600)
    return solid_to_world(solids, index, local)


__all__ = ["solid_object_labels"]
