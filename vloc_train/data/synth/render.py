"""Rendering the world from any 6-DoF camera pose, exactly.

Every pixel centre's ray (distortion undone once per camera, see ``camera.pixel_rays``)
is intersected with the ground plane z = 0. Colour comes from the orthophoto pyramid
(trilinear, so oblique views do not alias), the class from the class map (nearest). The
markers and the dynamic objects of the visit are then drawn analytically from the same
ground coordinates, so each lands exactly where ``cv2.projectPoints`` puts it. Depth is
the distance along the optical axis (camera z) to the ground point, 0 where the ray
misses the ground (class ``sky``).

A world with 3-D solids (``WorldConfig(structures=True)``) adds one step: every pixel's
ray is also intersected analytically (float64) with each solid whose bounding box can
show in the view (near-plane clipped, culled against per-tile ray bounds), and the
nearest hit wins over the ground. Class and depth then come from the solid; colour is
the orthophoto on the tops of buildings, cars and benches (their decals) and a
procedural per-material texture on walls, trunks, crowns and poles, shaded by a fixed
sun, and everything a solid hides from that sun (ground, roofs, walls, markers and
people on the ground) is darkened to the ambient light: cast shadows. Markers and people are drawn only where the ground is what the
pixel sees, so a solid in front hides them. A camera inside a solid (or within 1 mm of
one) is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from vloc_runtime.formats import CameraModel
from vloc_runtime.geometry import camera_to_world_to_rvec_tvec

from vloc_train.data.synth import classes as C
from vloc_train.data.synth.camera import max_ray_radius, pixel_rays
from vloc_train.data.synth.markers import SHEET_CELLS, marker_sheet
from vloc_train.data.synth.structures import (
    CAR_BODY,
    CAR_CABIN,
    CROWN,
    ORTHOPHOTO_TOPS,
    TRUNK,
    WALL,
    Structures,
    inside_solid,
    intersect,
    shadowed,
)
from vloc_train.data.synth.world import World, WorldObject, sheet_geometry

_SUBSAMPLES = ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25))


@dataclass
class Render:
    """One rendered view. ``image`` is BGR uint8; ``depth`` metres along the optical axis (float32, 0 = invalid).

    ``hit``: the pixel sees the ground (its ray meets z = 0 and no solid is nearer), where
    ``ground_x``/``ground_y`` are that ground point. ``solid``: index into
    ``world.structures`` of the solid the pixel sees, -1 elsewhere (None for flat worlds).
    """

    image: np.ndarray
    classes: np.ndarray
    depth: np.ndarray
    ground_x: np.ndarray
    ground_y: np.ndarray
    hit: np.ndarray
    pose: np.ndarray
    dynamic_objects: list[WorldObject]
    solid: np.ndarray | None = None


def within_model(camera: CameraModel, pose: np.ndarray, points_world: np.ndarray, margin: float = 1.3) -> np.ndarray:
    """Which points lie in front of the camera and inside the distortion model's valid field of view."""
    points_camera = (np.asarray(points_world, dtype=np.float64).reshape(-1, 3) - pose[:3, 3]) @ pose[:3, :3]
    depth = points_camera[:, 2]
    safe = np.where(depth > 1e-6, depth, 1.0)
    radius = np.hypot(points_camera[:, 0] / safe, points_camera[:, 1] / safe)
    return (depth > 1e-6) & (radius <= margin * max_ray_radius(camera))


def project_points(camera: CameraModel, pose: np.ndarray, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) of world points through ``cv2.projectPoints``, and their camera-frame depth (N,)."""
    points_world = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    rvec, tvec = camera_to_world_to_rvec_tvec(pose)
    pixels, _ = cv2.projectPoints(points_world, rvec, tvec, camera.camera_matrix, camera.distortion_coefficients)
    rotation_wc = pose[:3, :3].T
    depth = (points_world - pose[:3, 3]) @ rotation_wc[2]
    return pixels.reshape(-1, 2), depth


def ground_intersection(camera: CameraModel, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel: ground x, y (metres), depth along the optical axis, and whether the ray hits z = 0.

    Single precision (relative error ~1e-7, micrometres at these ranges) halves the cost of
    the largest arrays of a render; the geometry tests bound the result at 0.01 px.
    """
    rays = _rays32(camera)
    rotation = pose[:3, :3].astype(np.float32)
    centre = pose[:3, 3]
    if centre[2] <= 0:
        raise ValueError(f"camera at height {centre[2]:.3f} m: it must be above the ground (z > 0)")
    direction_z = rays @ rotation[2]
    hit = direction_z < -1e-9
    # Rays are (x, y, 1) in the camera frame, so the ray parameter is the optical-axis depth.
    depth = np.float32(-centre[2]) / np.where(hit, direction_z, np.float32(-np.inf))
    ground_x = (rays @ rotation[0]) * depth + np.float32(centre[0])
    ground_y = (rays @ rotation[1]) * depth + np.float32(centre[1])
    return ground_x, ground_y, depth, hit


def _rays32(camera: CameraModel) -> np.ndarray:
    rays = pixel_rays(camera)
    if _RAYS32_CACHE.get("key") is not rays:
        _RAYS32_CACHE["key"] = rays
        _RAYS32_CACHE["value"] = rays.astype(np.float32)
    return _RAYS32_CACHE["value"]


_RAYS32_CACHE: dict = {}


def render(world: World, camera: CameraModel, pose: np.ndarray, visit: int = 0,
           dynamic_objects: list[WorldObject] | None = None, shadows: bool = True) -> Render:
    """Render ``world`` from the camera-to-world ``pose``; people and animals as they are on ``visit``.

    ``shadows``: with 3-D solids, darken what they hide from the sun (colour only; a flat
    world has no shadows either way).
    """
    if world.structures is not None:
        return _render_with_solids(world, world.structures, camera, pose, visit, dynamic_objects, shadows)
    ground_x, ground_y, depth, hit = ground_intersection(camera, pose)
    col, row = world.to_px(ground_x, ground_y)
    map_x = col.astype(np.float32)
    map_y = row.astype(np.float32)
    classes = cv2.remap(world.class_map, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REFLECT_101)
    image = _sample_orthophoto(world, camera, pose, map_x, map_y, depth, hit)
    dynamic = world.dynamic_objects(visit) if dynamic_objects is None else dynamic_objects
    _draw_on_ground(world, camera, pose, image, classes, ground_x, ground_y, hit, dynamic)
    sky = ~hit
    if sky.any():
        classes[sky] = C.SKY
        image[sky] = _sky_colour(camera, pose)[sky]
    return Render(image, classes, depth.astype(np.float32, copy=False), ground_x, ground_y, hit, pose.copy(), list(dynamic))


def _draw_on_ground(world: World, camera: CameraModel, pose: np.ndarray, image: np.ndarray, classes: np.ndarray,
                    ground_x: np.ndarray, ground_y: np.ndarray, ground_seen: np.ndarray,
                    dynamic: list[WorldObject]) -> None:
    """Draw the markers and the visit's dynamic objects in view where the pixel sees the ground."""
    marker_radii = [sheet_geometry(m)[1] * math.sqrt(2.0) for m in world.markers]
    near_markers = possibly_in_view(camera, pose, [(m.x, m.y) for m in world.markers], marker_radii)
    _draw_markers(world, camera, pose, image, classes, ground_x, ground_y, ground_seen,
                  [m for m, near in zip(world.markers, near_markers) if near])
    near_objects = possibly_in_view(camera, pose, [(o.x, o.y) for o in dynamic],
                                    [0.5 * math.hypot(o.length_m, o.width_m) for o in dynamic])
    candidates = [obj for obj, near in zip(dynamic, near_objects) if near]
    boxes = _boxes_of(camera, pose, [obj.footprint(16) for obj in candidates])
    for obj, box in zip(candidates, boxes):
        if box is not None:
            _draw_dynamic(image, classes, ground_x, ground_y, ground_seen, obj, box)


def possibly_in_view(camera: CameraModel, pose: np.ndarray, centres_xy: list[tuple[float, float]],
                     radii_m: list[float]) -> np.ndarray:
    """Cheap conservative cull: which ground discs (centre, radius) may show in the image.

    One projection for all of them; a disc is kept when its projected centre lies within its
    projected radius (plus margin) of the frame, or when it is too close for that estimate.
    """
    if not centres_xy:
        return np.zeros(0, bool)
    centres = np.column_stack([np.asarray(centres_xy, dtype=np.float64), np.zeros(len(centres_xy))])
    radii = np.asarray(radii_m, dtype=np.float64)
    points_camera = (centres - pose[:3, 3]) @ pose[:3, :3]
    depth = points_camera[:, 2]
    close = depth < 3.0 * radii + 0.5
    usable = within_model(camera, pose, centres) & ~close
    keep = close & (depth > -radii)
    if usable.any():
        pixels, _ = project_points(camera, pose, centres[usable])
        reach = radii[usable] * max(camera.fx, camera.fy) / depth[usable] * 1.5 + 4.0
        inside = ((pixels[:, 0] >= -reach) & (pixels[:, 0] <= camera.image_width + reach)
                  & (pixels[:, 1] >= -reach) & (pixels[:, 1] <= camera.image_height + reach))
        keep[np.nonzero(usable)[0]] = inside
    return keep


def _sample_orthophoto(world: World, camera: CameraModel, pose: np.ndarray, map_x: np.ndarray, map_y: np.ndarray,
                       depth: np.ndarray, hit: np.ndarray) -> np.ndarray:
    level = _pyramid_levels(world, camera, pose, depth, hit)
    valid = level[hit] if hit.any() else np.zeros(1, np.float32)
    lowest, highest = int(math.floor(valid.min())), int(math.ceil(valid.max()))
    if highest - lowest == 0 or float(valid.max() - valid.min()) < 0.25:
        return _remap_level(world, int(round(float(np.median(valid)))), map_x, map_y)
    # Trilinear filtering as a chain of two-image blends: after step k every pixel whose level
    # is below k holds its final mix, and the others hold level k. Step k only matters where
    # the level lies in (k - 1, k + 1), so each level is sampled over that window alone.
    result = np.zeros(map_x.shape + (3,), np.uint8)
    for index in range(lowest, highest + 1):
        window = _window(level, index - 1.0 if index > lowest else -1.0, index + 1.0)
        if window is None:
            continue
        rows, cols = window
        sampled = _remap_level(world, index, map_x[rows, cols], map_y[rows, cols])
        if index == lowest:
            result[rows, cols] = sampled
            continue
        weight = np.clip(level[rows, cols] - (index - 1), 0.0, 1.0)
        result[rows, cols] = cv2.blendLinear(result[rows, cols], sampled, 1.0 - weight, weight)
    return result


def _window(level: np.ndarray, above: float, below: float) -> tuple[slice, slice] | None:
    """Bounding rows/columns of the pixels whose level lies strictly between ``above`` and ``below``."""
    inside = (level > above) & (level < below)
    rows = np.flatnonzero(inside.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(inside[rows[0]:rows[-1] + 1].any(axis=0))
    return slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1)


def _pyramid_levels(world: World, camera: CameraModel, pose: np.ndarray, depth: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """Per-pixel pyramid level (float) for a render, from the ground size of each pixel.

    The ground size of a pixel (geometric mean of its two sides, t |d|^1.5 / (f sqrt|d_z|)) in
    orthophoto pixels, log2. It varies smoothly, so it is computed on a coarse grid and
    interpolated.
    """
    step = 8
    rays = pixel_rays(camera)[::step, ::step]
    coarse_depth = depth[::step, ::step].astype(np.float32)
    direction_z = np.abs(rays @ pose[:3, 2]).astype(np.float32) + 1e-6
    squared = np.einsum("hwc,hwc->hw", rays, rays).astype(np.float32)
    footprint = coarse_depth * squared ** 0.75 / (np.sqrt(direction_z) * min(camera.fx, camera.fy) * world.resolution_m)
    top = len(world.pyramid) - 1.0
    coarse = np.clip(np.log2(np.maximum(footprint, 1e-6)), 0.0, top).astype(np.float32)
    # Sky samples have depth 0: give them their neighbours' level so the interpolation stays smooth.
    coarse_hit = hit[::step, ::step]
    if coarse_hit.any() and not coarse_hit.all():
        coarse[~coarse_hit] = float(coarse[coarse_hit].max())
    height, width = depth.shape
    full = cv2.resize(coarse, (coarse.shape[1] * step, coarse.shape[0] * step), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(full[:height, :width]) if full.shape[0] >= height and full.shape[1] >= width else \
        cv2.resize(coarse, (width, height), interpolation=cv2.INTER_LINEAR)


def _squared_norms(camera: CameraModel) -> np.ndarray:
    rays = pixel_rays(camera)
    key = id(rays)
    if _NORM_CACHE.get("key") != key:
        _NORM_CACHE["key"] = key
        _NORM_CACHE["value"] = np.einsum("hwc,hwc->hw", rays, rays).astype(np.float32)
    return _NORM_CACHE["value"]


_NORM_CACHE: dict = {}


def _remap_level(world: World, index: int, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    map_x, map_y = np.ascontiguousarray(map_x), np.ascontiguousarray(map_y)
    if index == 0:
        return cv2.remap(world.pyramid[0], map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    scale = 2.0 ** index
    # Level k pixel centres sit at (p + 0.5) / 2^k - 0.5 in level-0 coordinates.
    return cv2.remap(world.pyramid[index], (map_x + 0.5) / scale - 0.5, (map_y + 0.5) / scale - 0.5,
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)


def _bbox_of(camera: CameraModel, pose: np.ndarray, points_world: np.ndarray, pad: int = 2) -> tuple[int, int, int, int] | None:
    """Clipped pixel box around projected world points, or None if off-image or behind the camera.

    Outlines reaching outside the model's field of view get the whole image: the per-pixel
    tests that follow are exact either way.
    """
    valid = within_model(camera, pose, points_world)
    if not valid.any():
        return None
    if not valid.all():
        return 0, 0, camera.image_width, camera.image_height
    pixels, _ = project_points(camera, pose, points_world)
    u0, v0 = np.floor(pixels.min(axis=0)).astype(int) - pad
    u1, v1 = np.ceil(pixels.max(axis=0)).astype(int) + pad + 1
    u0, v0 = max(u0, 0), max(v0, 0)
    u1, v1 = min(u1, camera.image_width), min(v1, camera.image_height)
    if u1 <= u0 or v1 <= v0:
        return None
    return int(u0), int(v0), int(u1), int(v1)


def _boxes_of(camera: CameraModel, pose: np.ndarray, outlines: list[np.ndarray], pad: int = 2
              ) -> list[tuple[int, int, int, int] | None]:
    """:func:`_bbox_of` for many outlines with one projection call."""
    if not outlines:
        return []
    sizes = [len(outline) for outline in outlines]
    points = np.vstack(outlines)
    valid = within_model(camera, pose, points)
    pixels = np.zeros((len(points), 2))
    if valid.any():
        pixels[valid], _ = project_points(camera, pose, points[valid])
    boxes: list[tuple[int, int, int, int] | None] = []
    start = 0
    for size in sizes:
        part_valid, part = valid[start:start + size], pixels[start:start + size]
        start += size
        if not part_valid.any():
            boxes.append(None)
            continue
        if not part_valid.all():
            boxes.append((0, 0, camera.image_width, camera.image_height))
            continue
        u0, v0 = np.floor(part.min(axis=0)).astype(int) - pad
        u1, v1 = np.ceil(part.max(axis=0)).astype(int) + pad + 1
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, camera.image_width), min(v1, camera.image_height)
        boxes.append((int(u0), int(v0), int(u1), int(v1)) if u1 > u0 and v1 > v0 else None)
    return boxes


def _draw_markers(world: World, camera: CameraModel, pose: np.ndarray, image: np.ndarray, classes: np.ndarray,
                  ground_x: np.ndarray, ground_y: np.ndarray, hit: np.ndarray, markers: list) -> None:
    for marker in markers:
        half, sheet_half = sheet_geometry(marker)
        sheet = type(marker)(marker.id, marker.x, marker.y, marker.z, 2 * sheet_half, marker.yaw_deg)
        box = _bbox_of(camera, pose, _densify(sheet.corners_world()))
        if box is None:
            continue
        u0, v0, u1, v1 = box
        gx, gy = ground_x[v0:v1, u0:u1], ground_y[v0:v1, u0:u1]
        valid = hit[v0:v1, u0:u1]
        lx, ly = _marker_local(marker, gx, gy)
        inside_sheet = valid & (np.abs(lx) < sheet_half) & (np.abs(ly) < sheet_half)
        if not inside_sheet.any():
            continue
        cells = marker_sheet(marker.id).astype(np.float32)
        cell_m = 2 * sheet_half / SHEET_CELLS
        # Ground steps per pixel, for a 2x2 supersample that keeps the printed edges smooth.
        du_x, du_y = np.gradient(gx, axis=1) if gx.shape[1] > 1 else np.zeros_like(gx), \
            np.gradient(gy, axis=1) if gy.shape[1] > 1 else np.zeros_like(gy)
        dv_x, dv_y = np.gradient(gx, axis=0) if gx.shape[0] > 1 else np.zeros_like(gx), \
            np.gradient(gy, axis=0) if gy.shape[0] > 1 else np.zeros_like(gy)
        printed_sum = np.zeros(gx.shape, np.float32)
        on_sheet = np.zeros(gx.shape, np.float32)
        for su, sv in _SUBSAMPLES:
            sx, sy = _marker_local(marker, gx + su * du_x + sv * dv_x, gy + su * du_y + sv * dv_y)
            column = np.clip(np.floor((sx + sheet_half) / cell_m), 0, SHEET_CELLS - 1).astype(np.int32)
            row_index = np.clip(np.floor((sheet_half - sy) / cell_m), 0, SHEET_CELLS - 1).astype(np.int32)
            on = (np.abs(sx) < sheet_half) & (np.abs(sy) < sheet_half)
            printed_sum += np.where(on, cells[row_index, column], 0.0)
            on_sheet += on
        crop = image[v0:v1, u0:u1]
        background = crop.astype(np.float32)
        printed = (printed_sum / np.maximum(on_sheet, 1.0) / 255.0)[..., None]
        paper = np.array([232.0, 236.0, 238.0], np.float32) * printed + 18.0 * (1.0 - printed)
        # Sub-samples that fell off the sheet keep the ground colour.
        weight = (on_sheet / 4.0)[..., None]
        blended = background * (1.0 - weight) + paper * weight
        touched = valid & (on_sheet > 0)
        crop[touched] = np.clip(blended[touched], 0, 255).astype(np.uint8)
        class_crop = classes[v0:v1, u0:u1]
        class_crop[valid & (np.abs(lx) <= half) & (np.abs(ly) <= half)] = C.MARKER
        quiet = inside_sheet & ~((np.abs(lx) <= half) & (np.abs(ly) <= half))
        class_crop[quiet] = C.PAVEMENT


def _marker_local(marker, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World ground coordinates to the marker's own frame (its +x is east rotated by yaw)."""
    yaw = math.radians(marker.yaw_deg)
    dx, dy = x - marker.x, y - marker.y
    return dx * math.cos(yaw) + dy * math.sin(yaw), -dx * math.sin(yaw) + dy * math.cos(yaw)


def _draw_dynamic(image: np.ndarray, classes: np.ndarray, ground_x: np.ndarray, ground_y: np.ndarray,
                  hit: np.ndarray, obj: WorldObject, box: tuple[int, int, int, int]) -> None:
    u0, v0, u1, v1 = box
    gx, gy = ground_x[v0:v1, u0:u1], ground_y[v0:v1, u0:u1]
    inside = hit[v0:v1, u0:u1] & obj.contains(gx, gy)
    if not inside.any():
        return
    lx, ly = obj.local(gx, gy)
    u, v = lx / (obj.length_m / 2), ly / (obj.width_m / 2)
    body = np.array(obj.colour, np.float32)
    colour = np.broadcast_to(body, gx.shape + (3,)).copy()
    radial = np.sqrt(u * u + v * v)
    colour *= (1.05 - 0.35 * np.clip(radial, 0, 1) ** 2)[..., None]
    if obj.class_id == C.PERSON:
        head = (u * u + v * v) < 0.28
        colour[head] = (40, 60, 90) if obj.index % 3 else (30, 30, 30)
    else:
        head = ((u - 0.78) ** 2 * 4 + v * v * 1.5) < 0.3
        colour[head] = body * 0.7
    image[v0:v1, u0:u1][inside] = np.clip(colour[inside], 0, 255).astype(np.uint8)
    classes[v0:v1, u0:u1][inside] = obj.class_id


def _sky_colour(camera: CameraModel, pose: np.ndarray) -> np.ndarray:
    """A vertical gradient by ray elevation: pale at the horizon, deeper blue above."""
    rays = pixel_rays(camera)
    direction = rays @ pose[:3, :3].T
    elevation = direction[..., 2] / np.linalg.norm(direction, axis=-1)
    t = np.clip(elevation, 0, 1)[..., None].astype(np.float32)
    horizon = np.array([235, 225, 210], np.float32)
    zenith = np.array([200, 140, 80], np.float32)
    return (horizon * (1 - t) + zenith * t).astype(np.uint8)


def _densify(corners: np.ndarray, per_side: int = 8) -> np.ndarray:
    """Points along a closed polygon's edges: distortion bends straight edges in the image."""
    corners = np.asarray(corners, dtype=np.float64)
    t = (np.arange(per_side) / per_side)[None, :, None]
    following = np.roll(corners, -1, axis=0)
    return (corners[:, None, :] + (following - corners)[:, None, :] * t).reshape(-1, corners.shape[1])


# ----- worlds with 3-D solids -------------------------------------------------------------------

# Sun for shading the solids: from the south-east, 50 degrees up. Horizontal faces get
# factor 1, so roofs match the ground's (unshaded) orthophoto.
_SUN = np.array([math.cos(math.radians(50)) * math.cos(math.radians(-40)),
                 math.cos(math.radians(50)) * math.sin(math.radians(-40)), math.sin(math.radians(50))])
_AMBIENT = 0.45
_TILE_PX = 16
_MIN_CLEARANCE_M = 1e-3


def _render_with_solids(world: World, solids: Structures, camera: CameraModel, pose: np.ndarray, visit: int,
                        dynamic_objects: list[WorldObject] | None, shadows: bool = True) -> Render:
    centre = pose[:3, 3]
    # On a surface counts as inside: rays leaving from it would see through the solid (t = 0 is no hit).
    if inside_solid(world, centre[None, :], margin_m=_MIN_CLEARANCE_M)[0]:
        index = _containing_solid(world, solids, centre)
        raise ValueError(f"camera at ({centre[0]:.3f}, {centre[1]:.3f}, {centre[2]:.3f}) is inside (or within "
                         f"1 mm of) the {solids.describe(index)}: move it out (presets lift such poses, see clear_altitude)")
    ground_x, ground_y, ground_depth, ground_hit = ground_intersection(camera, pose)
    solid_t, solid_index, normal = trace_solids(solids, camera, pose)
    in_front = solid_t < np.where(ground_hit, ground_depth, np.float32(np.inf))
    ground_seen = ground_hit & ~in_front
    depth = np.where(in_front, solid_t, np.where(ground_hit, ground_depth, 0.0)).astype(np.float32)
    solid_index = np.where(in_front, solid_index, -1).astype(np.int32)
    rows, cols = np.nonzero(in_front)
    index = solid_index[rows, cols]
    rays = pixel_rays(camera)[rows, cols] @ pose[:3, :3].T
    points = centre + solid_t[rows, cols, None] * rays
    face_normal = normal[rows, cols].astype(np.float64)
    # Tops of buildings, cars and benches show the orthophoto, sampled like the ground.
    top = (face_normal[:, 2] > 0.999) & np.isin(solids.material[index], ORTHOPHOTO_TOPS)
    sample_x, sample_y = ground_x.copy(), ground_y.copy()
    sample_x[rows[top], cols[top]] = points[top, 0]
    sample_y[rows[top], cols[top]] = points[top, 1]
    sampled = ground_seen.copy()
    sampled[rows[top], cols[top]] = True
    col, row = world.to_px(sample_x, sample_y)
    map_x, map_y = col.astype(np.float32), row.astype(np.float32)
    classes = cv2.remap(world.class_map, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REFLECT_101)
    image = _sample_orthophoto(world, camera, pose, map_x, map_y, np.where(sampled, depth, 0.0), sampled)
    classes[rows, cols] = solids.class_id[index]
    sides = ~top
    if sides.any():
        image[rows[sides], cols[sides]] = _solid_colours(solids, index[sides], points[sides], face_normal[sides])
    shadow = _shadow_factors(solids, ground_x, ground_y, ground_seen, rows, cols, points, face_normal) \
        if shadows else None
    dynamic = world.dynamic_objects(visit) if dynamic_objects is None else dynamic_objects
    _draw_on_ground(world, camera, pose, image, classes, ground_x, ground_y, ground_seen, dynamic)
    if shadow is not None:
        # After the markers and people: they lie on the ground, so the ground's shadow is theirs.
        shadow_rows, shadow_cols, factor = shadow
        image[shadow_rows, shadow_cols] = np.clip(image[shadow_rows, shadow_cols] * factor[:, None], 0, 255
                                                  ).astype(np.uint8)
    sky = ~(ground_hit | in_front)
    if sky.any():
        classes[sky] = C.SKY
        image[sky] = _sky_colour(camera, pose)[sky]
    return Render(image, classes, depth, ground_x, ground_y, ground_seen, pose.copy(), list(dynamic), solid_index)


def _shadow_factors(solids: Structures, ground_x: np.ndarray, ground_y: np.ndarray, ground_seen: np.ndarray,
                    rows: np.ndarray, cols: np.ndarray, points: np.ndarray, normals: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels in a solid's shadow and the factor that leaves them the ambient light only.

    Surfaces turned from the sun are already at ambient; only lit ones are tested.
    """
    ground_rows, ground_cols = np.nonzero(ground_seen)
    ground = np.column_stack([ground_x[ground_rows, ground_cols], ground_y[ground_rows, ground_cols],
                              np.zeros(ground_rows.size)]).astype(np.float64)
    facing = normals @ _SUN
    lit = facing > 1e-6
    all_rows = np.concatenate([ground_rows, rows[lit]])
    all_cols = np.concatenate([ground_cols, cols[lit]])
    all_points = np.vstack([ground, points[lit]])
    cosine = np.concatenate([np.full(ground_rows.size, _SUN[2]), facing[lit]])
    hidden = shadowed(solids, all_points, _SUN)
    factor = _AMBIENT / (_AMBIENT + (1.0 - _AMBIENT) * cosine[hidden])
    return all_rows[hidden], all_cols[hidden], factor


def _containing_solid(world: World, solids: Structures, point: np.ndarray) -> int:
    from vloc_train.data.synth.structures import signed_distances

    values = [float(signed_distances(solids, i, point[None, :], buried=False)[0]) for i in range(len(solids))]
    return int(np.argmin(values))


def trace_solids(solids: Structures, camera: CameraModel, pose: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel: optical-axis depth of the nearest solid (inf = none), its index (-1) and the world normal there.

    Only solids whose bounding box can show are traced, each over the pixel window that
    its near-plane-clipped box covers (from per-tile bounds of the normalised rays, which
    are exact, so distortion cannot push a solid outside its window).
    """
    height, width = camera.image_height, camera.image_width
    best = np.full((height, width), np.inf)
    which = np.full((height, width), -1, np.int32)
    normal = np.zeros((height, width, 3), np.float32)
    if len(solids) == 0:
        return best, which, normal
    windows = _solid_windows(solids, camera, pose)
    if not windows:
        return best, which, normal
    rays_world = pixel_rays(camera) @ pose[:3, :3].T
    centre = pose[:3, 3]
    for index, (r0, r1, c0, c1) in windows:
        t, n = intersect(solids, index, centre, rays_world[r0:r1, c0:c1])
        closer = t < best[r0:r1, c0:c1]
        if not closer.any():
            continue
        best[r0:r1, c0:c1][closer] = t[closer]
        which[r0:r1, c0:c1][closer] = index
        normal[r0:r1, c0:c1][closer] = n[closer]
    return best, which, normal


_EDGES = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]


def _solid_windows(solids: Structures, camera: CameraModel, pose: np.ndarray
                   ) -> list[tuple[int, tuple[int, int, int, int]]]:
    """(solid index, (row0, row1, col0, col1)) for every solid whose bounding box may show."""
    near_plane = 1e-3
    corners = (solids.corners() - pose[:3, 3]) @ pose[:3, :3]  # camera frame, (S, 8, 3)
    a, b = corners[:, [e[0] for e in _EDGES]], corners[:, [e[1] for e in _EDGES]]
    za, zb = a[..., 2], b[..., 2]
    crossing = (za - near_plane) * (zb - near_plane) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        fraction = np.where(crossing, (near_plane - za) / (zb - za), 0.0)
    clipped = a + (b - a) * fraction[..., None]
    points = np.concatenate([corners, clipped], axis=1)
    valid = np.concatenate([corners[..., 2] >= near_plane, crossing], axis=1)
    depth = np.where(valid, points[..., 2], 1.0)
    x, y = points[..., 0] / depth, points[..., 1] / depth
    x_lo = np.where(valid, x, np.inf).min(axis=1)
    x_hi = np.where(valid, x, -np.inf).max(axis=1)
    y_lo = np.where(valid, y, np.inf).min(axis=1)
    y_hi = np.where(valid, y, -np.inf).max(axis=1)
    tiles = _tile_bounds(camera)
    t_xlo, t_xhi, t_ylo, t_yhi = tiles
    overlap = ((t_xhi[None] >= x_lo[:, None, None]) & (t_xlo[None] <= x_hi[:, None, None])
               & (t_yhi[None] >= y_lo[:, None, None]) & (t_ylo[None] <= y_hi[:, None, None]))
    windows = []
    height, width = camera.image_height, camera.image_width
    for index in np.flatnonzero(valid.any(axis=1) & overlap.any(axis=(1, 2))):
        tile_rows = np.flatnonzero(overlap[index].any(axis=1))
        tile_cols = np.flatnonzero(overlap[index].any(axis=0))
        windows.append((int(index), (int(tile_rows[0]) * _TILE_PX, min(height, (int(tile_rows[-1]) + 1) * _TILE_PX),
                                     int(tile_cols[0]) * _TILE_PX, min(width, (int(tile_cols[-1]) + 1) * _TILE_PX))))
    return windows


def _tile_bounds(camera: CameraModel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Min and max of the normalised ray x and y over each 16 x 16 pixel tile (cached per camera)."""
    rays = pixel_rays(camera)
    if _TILE_CACHE.get("key") is rays:
        return _TILE_CACHE["value"]
    height, width = rays.shape[:2]
    rows, cols = -(-height // _TILE_PX), -(-width // _TILE_PX)
    padded = np.full((rows * _TILE_PX, cols * _TILE_PX, 2), np.nan)
    padded[:height, :width] = rays[..., :2]
    blocks = padded.reshape(rows, _TILE_PX, cols, _TILE_PX, 2)
    low = np.nanmin(blocks, axis=(1, 3))
    high = np.nanmax(blocks, axis=(1, 3))
    value = (low[..., 0], high[..., 0], low[..., 1], high[..., 1])
    _TILE_CACHE["key"] = rays
    _TILE_CACHE["value"] = value
    return value


_TILE_CACHE: dict = {}


def _solid_colours(solids: Structures, index: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """BGR uint8 of solid surface points: a per-material texture (a function of the point), sun-shaded."""
    material = solids.material[index]
    base = solids.colour[index].astype(np.float64)
    yaw = np.radians(solids.yaw_deg[index])
    rel = points - solids.centre[index]
    local_x = rel[:, 0] * np.cos(yaw) + rel[:, 1] * np.sin(yaw)
    local_y = -rel[:, 0] * np.sin(yaw) + rel[:, 1] * np.cos(yaw)
    height = points[:, 2]
    grain = _noise3(points, 0.08, 11)
    colour = base * (1.0 + 0.06 * grain)[:, None]
    # Along-face coordinate of a box wall: local y on the +-x faces, local x on the +-y faces.
    normal_local_x = normals[:, 0] * np.cos(yaw) + normals[:, 1] * np.sin(yaw)
    along = np.where(np.abs(normal_local_x) > 0.5, local_y, local_x)
    wall = material == WALL
    if wall.any():
        storey = np.mod(height, 3.0)
        bay = np.mod(along + 0.6, 2.4)
        window = wall & (storey > 0.9) & (storey < 2.2) & (bay > 0.6) & (bay < 1.8) & (np.abs(normals[:, 2]) < 0.5)
        colour[window] = np.array([92.0, 74.0, 60.0]) * (1.0 + 0.15 * _noise3(points[window], 0.6, 5))[:, None]
    body = material == CAR_BODY
    if body.any():
        colour[body & (height < 0.32)] = (28.0, 28.0, 30.0)  # wheels and the shadow under the sill
    cabin = material == CAR_CABIN
    if cabin.any():
        pillar = np.abs(along) > 0.9 * np.maximum(np.where(np.abs(normal_local_x) > 0.5, solids.half[index, 1],
                                                           solids.half[index, 0]), 1e-6)
        glass = cabin & ~pillar & (np.abs(normals[:, 2]) < 0.5)
        colour[glass] = (52.0, 44.0, 40.0)
    trunk = material == TRUNK
    if trunk.any():
        bark = _noise3(points[trunk] * np.array([6.0, 6.0, 0.8]), 0.5, 3)
        colour[trunk] = base[trunk] * (1.0 + 0.3 * bark)[:, None]
    crown = material == CROWN
    if crown.any():
        leaves = _noise3(points[crown], 0.15, 7)
        clumps = _noise3(points[crown], 0.45, 9)
        colour[crown] = base[crown] * (0.85 + 0.25 * leaves + 0.2 * clumps)[:, None]
    lit = _AMBIENT + (1.0 - _AMBIENT) * np.clip(normals @ _SUN, 0.0, 1.0)
    shade = lit / (_AMBIENT + (1.0 - _AMBIENT) * _SUN[2])
    return np.clip(colour * shade[:, None], 0, 255).astype(np.uint8)


def _noise3(points: np.ndarray, cell_m: float, seed: int) -> np.ndarray:
    """Smooth 3-D value noise in [-1, 1] of world points: the same point always gets the same value."""
    scaled = np.asarray(points, np.float64) / cell_m
    base = np.floor(scaled)
    fraction = scaled - base
    smooth = fraction * fraction * (3.0 - 2.0 * fraction)
    cell = base.astype(np.int64)
    total = np.zeros(len(scaled))
    for dx in (0, 1):
        wx = smooth[:, 0] if dx else 1.0 - smooth[:, 0]
        for dy in (0, 1):
            wy = smooth[:, 1] if dy else 1.0 - smooth[:, 1]
            for dz in (0, 1):
                wz = smooth[:, 2] if dz else 1.0 - smooth[:, 2]
                total += wx * wy * wz * _hash01(cell[:, 0] + dx, cell[:, 1] + dy, cell[:, 2] + dz, seed)
    return total * 2.0 - 1.0


def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """A fixed integer hash of lattice points to [0, 1) (wrapping uint64 arithmetic)."""
    with np.errstate(over="ignore"):
        h = (ix.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) ^ (iy.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F))
        h ^= iz.astype(np.uint64) * np.uint64(0x165667B19E3779F9) + np.uint64(seed)
        h ^= h >> np.uint64(29)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(32)
    return (h >> np.uint64(40)).astype(np.float64) / float(1 << 24)
