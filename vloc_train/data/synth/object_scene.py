"""The object-loop scene (seed 001): a semantic library of place objects and movers on top of a world.

Only the ``objects`` preset uses this; the world, its class map and every other preset stay as
they were. The scene adds, as analytic ground decals drawn after the render (like the people and
animals of ``render.py``, so their edges stay sharp at any range):

- static kinds (``SCENE_STATIC``): dumpster, fountain, kiosk, planter, picnic table, bus shelter,
  container, solar panel, manhole, statue, water tank. With the world's painted cars, benches and
  trees that is a library of 14 static classes. They stay put across visits.
- dynamic kinds (``SCENE_DYNAMIC``): a delivery van and a bicycle that park somewhere else each
  visit (or are gone), beside the world's people and animals: 4 dynamic classes.

Height: the world is a plane, so the objects are flat decals; each casts a drop shadow (its
footprint shifted away from the sun by its nominal height) that gives it the look of standing
out of the ground, but there is no parallax and no occlusion by height. Dynamic objects are drawn
last and do hide what they cover (a van parked on a manhole hides it, and its label goes when
less than 2/3 of it shows).

Weather (``apply_weather``): clear, haze (a veil towards a grey-blue sky colour) or rain (darker,
hazier, slanted streaks), applied before the camera condition of ``conditions.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from vloc_runtime.formats import CameraModel

from vloc_train.data.synth import classes as C
from vloc_train.data.synth.render import Render, _boxes_of, _draw_dynamic, project_points, within_model
from vloc_train.data.synth.world import World, WorldObject


@dataclass(frozen=True)
class SceneKind:
    """One object class of the scene: footprint size range (m), shape, nominal height (m), look."""

    name: str
    length_m: tuple[float, float]
    width_m: tuple[float, float]
    shape: str
    height_m: float
    colours_bgr: tuple[tuple[int, int, int], ...]
    pattern: str


SCENE_STATIC: tuple[SceneKind, ...] = (
    SceneKind("dumpster", (1.7, 2.0), (1.0, 1.2), "rect", 1.3, ((40, 90, 30), (20, 60, 110), (70, 70, 70)), "lid"),
    SceneKind("fountain", (2.8, 3.4), (2.8, 3.4), "ellipse", 0.6, ((170, 175, 180),), "water"),
    SceneKind("kiosk", (2.2, 2.6), (2.0, 2.4), "rect", 2.6, ((40, 40, 190), (30, 120, 200)), "stripes"),
    SceneKind("planter", (1.1, 1.4), (1.1, 1.4), "rect", 0.6, ((60, 90, 130),), "soil"),
    SceneKind("picnic_table", (1.8, 2.0), (1.5, 1.7), "rect", 0.8, ((60, 110, 160),), "planks"),
    SceneKind("bus_shelter", (3.0, 3.6), (1.3, 1.6), "rect", 2.5, ((200, 170, 120),), "glass"),
    SceneKind("container", (4.0, 4.8), (1.8, 2.1), "rect", 2.5, ((20, 110, 220), (140, 60, 30), (50, 50, 170)), "ribs"),
    SceneKind("solar_panel", (2.0, 2.4), (1.2, 1.4), "rect", 1.0, ((110, 40, 20),), "grid"),
    SceneKind("manhole", (0.9, 1.1), (0.9, 1.1), "ellipse", 0.0, ((55, 55, 60),), "hatch"),
    SceneKind("statue", (1.4, 1.7), (1.4, 1.7), "rect", 2.2, ((150, 160, 165),), "plinth"),
    SceneKind("water_tank", (1.8, 2.2), (1.8, 2.2), "ellipse", 2.0, ((235, 235, 235), (160, 200, 200)), "rings"),
)
SCENE_DYNAMIC: tuple[SceneKind, ...] = (
    SceneKind("van", (4.4, 4.9), (1.9, 2.1), "rect", 2.2, ((240, 240, 240), (30, 200, 230)), "van"),
    SceneKind("bicycle", (1.6, 1.8), (0.5, 0.6), "rect", 1.0, ((30, 30, 200), (30, 30, 30), (200, 120, 30)), "bike"),
)
WORLD_STATIC = ("car", "bench", "tree")
WORLD_DYNAMIC = ("person", "animal")
# The YOLO classes of the objects preset: the world's five first (their old ids), then the scene's.
BOX_NAMES: list[str] = ["car", "person", "bench", "animal", "tree"] + [k.name for k in SCENE_STATIC + SCENE_DYNAMIC]
STATIC_NAMES: list[str] = list(WORLD_STATIC) + [k.name for k in SCENE_STATIC]
DYNAMIC_NAMES: list[str] = list(WORLD_DYNAMIC) + [k.name for k in SCENE_DYNAMIC]
# Away from the sun (render.py's sun: azimuth -40 deg, elevation 50 deg): shadow shift per metre of height.
_SHADOW_PER_M = np.array([-math.cos(math.radians(-40)), -math.sin(math.radians(-40))]) / math.tan(math.radians(50))
_SCENE_CLASS = 255  # what scene pixels read as in the render's internal class map (no world class)
WEATHERS = ("clear", "haze", "rain")


@dataclass(frozen=True)
class SceneObject:
    """A scene object: its kind (index into ``BOX_NAMES``), its ground footprint and colour."""

    box_class: int
    obj: WorldObject
    height_m: float
    pattern: str

    @property
    def uid(self) -> int:
        return self.obj.index


@dataclass
class ObjectScene:
    """Static scene objects and the movers' homes, a function of the world and the seed."""

    static: list[SceneObject]
    movers: list[tuple[SceneKind, int, float, float, tuple[int, int, int], int]]  # kind, box class, home x, y, colour, uid
    seed: int

    def dynamic(self, visit: int, world: World) -> list[SceneObject]:
        """Where the vans and bicycles are parked on ``visit``: up to 12 m from home, absent one time in four."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 7070, int(visit)]))
        objects = []
        for kind, box_class, x, y, colour, uid in self.movers:
            present = rng.random() < 0.75
            angle, distance = rng.uniform(0, 2 * math.pi), rng.uniform(2.0, 12.0)
            yaw = float(rng.uniform(0, 360))
            length, width = float(rng.uniform(*kind.length_m)), float(rng.uniform(*kind.width_m))
            px = float(np.clip(x + distance * math.cos(angle), 2.0, world.extent_m - 2.0))
            py = float(np.clip(y + distance * math.sin(angle), 2.0, world.extent_m - 2.0))
            if present and world.class_at(px, py) in (C.ROAD, C.PAVEMENT, C.GRASS):
                objects.append(SceneObject(box_class, WorldObject(C.CAR, round(px, 4), round(py, 4), round(yaw, 3),
                                                                  length, width, kind.shape, colour, uid),
                                           kind.height_m, kind.pattern))
        return objects


def build_scene(world: World, seed: int, density_per_100m2: float = 1.6, movers_per_100m2: float = 0.35) -> ObjectScene:
    """Scatter the static kinds over the world's open ground (not on buildings, water or roads' centre lines)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 6060]))
    area = world.extent_m ** 2
    taken = [(o.x, o.y, 0.5 * math.hypot(o.length_m, o.width_m)) for o in world.static_objects]
    static: list[SceneObject] = []
    uid = 100000
    wanted = int(round(area / 100.0 * density_per_100m2))
    for _attempt in range(wanted * 30):
        if len(static) >= wanted:
            break
        kind_index = int(rng.integers(len(SCENE_STATIC)))
        kind = SCENE_STATIC[kind_index]
        length, width = float(rng.uniform(*kind.length_m)), float(rng.uniform(*kind.width_m))
        if kind.shape == "ellipse" and kind.pattern != "water":
            width = length  # round things are round
        radius = 0.5 * math.hypot(length, width)
        x, y = rng.uniform(radius + 1, world.extent_m - radius - 1, 2)
        if world.dominant_class(float(x), float(y), radius) not in (C.PAVEMENT, C.GRASS):
            continue
        if any(math.hypot(x - tx, y - ty) < radius + tr + 0.8 for tx, ty, tr in taken):
            continue
        colour = kind.colours_bgr[int(rng.integers(len(kind.colours_bgr)))]
        yaw = float(rng.uniform(0, 180)) if kind.shape == "rect" else 0.0
        obj = WorldObject(C.CAR, round(float(x), 4), round(float(y), 4), round(yaw, 3), length, width, kind.shape, colour, uid)
        static.append(SceneObject(len(WORLD_STATIC) + len(WORLD_DYNAMIC) + kind_index, obj, kind.height_m, kind.pattern))
        taken.append((float(x), float(y), radius))
        uid += 1
    movers = []
    for _ in range(int(round(area / 100.0 * movers_per_100m2))):
        kind_index = int(rng.integers(len(SCENE_DYNAMIC)))
        kind = SCENE_DYNAMIC[kind_index]
        x, y = rng.uniform(3, world.extent_m - 3, 2)
        colour = kind.colours_bgr[int(rng.integers(len(kind.colours_bgr)))]
        box_class = len(WORLD_STATIC) + len(WORLD_DYNAMIC) + len(SCENE_STATIC) + kind_index
        movers.append((kind, box_class, float(x), float(y), colour, uid))
        uid += 1
    return ObjectScene(static, movers, int(seed))


def _pattern_colour(item: SceneObject, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Per-pixel BGR of a scene object; u, v in [-1, 1] along its length and width."""
    base = np.array(item.obj.colour, np.float32)
    colour = np.broadcast_to(base, u.shape + (3,)).copy()
    p = item.pattern
    edge = np.maximum(np.abs(u), np.abs(v)) if item.obj.shape == "rect" else np.sqrt(u * u + v * v)
    if p == "lid":
        colour[np.abs(u) < 0.06] *= 0.5
        colour[edge > 0.88] *= 0.6
    elif p == "water":
        colour[edge < 0.78] = (200, 140, 60)
        colour[edge < 0.18] = (200, 200, 200)
    elif p == "stripes":
        colour[(np.floor((u + 1) * 4) % 2 == 0) & (edge < 0.9)] = (235, 235, 235)
    elif p == "soil":
        colour[edge < 0.75] = (40, 130, 60)
        colour[(edge < 0.75) & (((u * 7).astype(int) + (v * 7).astype(int)) % 3 == 0)] = (30, 160, 90)
    elif p == "planks":
        colour[(np.abs(v) > 0.55) & (np.abs(v) < 0.85)] *= 0.7
        colour[np.abs(v) >= 0.85] = (40, 40, 40)
        colour[(np.floor((u + 1) * 6) % 2 == 0) & (np.abs(v) < 0.55)] *= 0.85
    elif p == "glass":
        colour[edge > 0.85] = (50, 50, 50)
        colour[(v > 0.7) & (edge <= 0.85)] = (90, 90, 90)
    elif p == "ribs":
        colour[np.floor((u + 1) * 12) % 2 == 0] *= 0.75
        colour[edge > 0.94] *= 0.55
    elif p == "grid":
        cells = (np.abs(((u + 1) * 4) % 1 - 0.5) > 0.44) | (np.abs(((v + 1) * 3) % 1 - 0.5) > 0.42)
        colour[cells] = (200, 200, 200)
    elif p == "hatch":
        colour[(np.floor((u + v + 2) * 5) % 2 == 0) & (edge < 0.85)] *= 0.6
        colour[edge >= 0.85] = (120, 120, 125)
    elif p == "plinth":
        colour[edge < 0.6] = (60, 90, 70)
        colour[np.sqrt(u * u + v * v) < 0.3] = (30, 60, 50)
    elif p == "rings":
        colour[(np.floor(np.sqrt(u * u + v * v) * 5) % 2) == 1] *= 0.8
        colour[np.sqrt(u * u + v * v) < 0.15] = (80, 80, 80)
    elif p == "van":
        colour[u > 0.62] = (60, 60, 60)
        colour[(u > 0.7) & (np.abs(v) < 0.8)] = (150, 110, 80)
        colour[(u < 0.4) & (np.abs(v) < 0.6) & (np.floor((u + 1) * 8) % 2 == 0)] *= 0.8
    elif p == "bike":
        wheels = ((np.abs(u) - 0.62) ** 2 * 5 + v * v) < 0.9
        colour[~wheels & (np.abs(v) > 0.35)] *= 0.45  # the panniers
        colour[wheels] = (25, 25, 25)
        colour[np.abs(u) < 0.12] = (60, 60, 60)  # the saddle
    return colour


def draw_scene(world: World, camera: CameraModel, view: Render, scene: ObjectScene, visit: int,
               dynamic: bool = True) -> tuple[np.ndarray, list[SceneObject]]:
    """Draw the scene into ``view`` (in place), then the visit's movers on top; returns the instance map and movers.

    The instance map holds each pixel's scene object ``uid`` (0 = none). ``view.dynamic_objects``
    must be empty on entry (render with ``dynamic_objects=[]``): with ``dynamic`` the world's people
    and animals of ``visit`` are drawn here after the static scene, so they cover it, and
    ``view.dynamic_objects`` is set to them for ``labels.object_labels``.
    """
    if view.dynamic_objects:
        raise ValueError("draw_scene needs a render without dynamic objects (render(..., dynamic_objects=[]))")
    instance = np.zeros(view.classes.shape, np.int32)
    _draw_items(camera, view, scene.static, instance)
    movers: list[SceneObject] = []
    if dynamic:
        people = world.dynamic_objects(visit)
        boxes = _boxes_of(camera, view.pose, [obj.footprint(16) for obj in people])
        for obj, box in zip(people, boxes):
            if box is not None:
                _draw_dynamic(view.image, view.classes, view.ground_x, view.ground_y, view.hit, obj, box)
        instance[np.isin(view.classes, (C.PERSON, C.ANIMAL))] = 0
        view.dynamic_objects = people
        movers = scene.dynamic(visit, world)
        _draw_items(camera, view, movers, instance)
    return instance, movers


def _draw_items(camera: CameraModel, view: Render, items: list[SceneObject], instance: np.ndarray) -> None:
    near = [item for item in items if _maybe_in_view(view, item.obj, item.height_m)]
    shadows = [_shifted(item.obj, item.height_m) for item in near]
    outlines = [np.vstack([item.obj.footprint(16), shadow.footprint(16)]) for item, shadow in zip(near, shadows)]
    for item, shadow, box in zip(near, shadows, _boxes_of(camera, view.pose, outlines)):
        if box is None:
            continue
        u0, v0, u1, v1 = box
        gx, gy = view.ground_x[v0:v1, u0:u1], view.ground_y[v0:v1, u0:u1]
        hit = view.hit[v0:v1, u0:u1]
        inside = hit & item.obj.contains(gx, gy)
        if item.height_m > 0:
            shade = hit & shadow.contains(gx, gy) & ~inside
            if shade.any():
                patch = view.image[v0:v1, u0:u1]
                patch[shade] = (patch[shade].astype(np.float32) * 0.55).astype(np.uint8)
        if not inside.any():
            continue
        lx, ly = item.obj.local(gx, gy)
        colour = _pattern_colour(item, lx / (item.obj.length_m / 2), ly / (item.obj.width_m / 2))
        view.image[v0:v1, u0:u1][inside] = np.clip(colour[inside], 0, 255).astype(np.uint8)
        view.classes[v0:v1, u0:u1][inside] = _SCENE_CLASS
        instance[v0:v1, u0:u1][inside] = item.uid


def _shifted(obj: WorldObject, height_m: float) -> WorldObject:
    dx, dy = _SHADOW_PER_M * height_m * 0.5
    return WorldObject(obj.class_id, obj.x + float(dx), obj.y + float(dy), obj.yaw_deg, obj.length_m, obj.width_m, obj.shape)


def _maybe_in_view(view: Render, obj: WorldObject, height_m: float) -> bool:
    hit_x, hit_y = view.ground_x[view.hit], view.ground_y[view.hit]
    if hit_x.size == 0:
        return False
    reach = max(obj.length_m, obj.width_m) + height_m
    return bool(hit_x.min() - reach <= obj.x <= hit_x.max() + reach and hit_y.min() - reach <= obj.y <= hit_y.max() + reach)


def scene_labels(camera: CameraModel, view: Render, items: list[SceneObject], instance: np.ndarray,
                 min_visible: float) -> list[tuple[int, int, tuple[float, float, float, float], float]]:
    """(box class, uid, clipped xyxy box, visible fraction) of the scene objects at least ``min_visible`` visible.

    Visible fraction = pixels showing the object / the area of its projected footprint (outside the
    frame included), the rule of ``labels.object_labels``.
    """
    out = []
    width, height = camera.image_width, camera.image_height
    for item in items:
        if not _maybe_in_view(view, item.obj, 0.0):
            continue
        outline = item.obj.footprint(32)
        if not within_model(camera, view.pose, outline).all():
            continue
        pixels, _ = project_points(camera, view.pose, outline)
        x, y = pixels[:, 0], pixels[:, 1]
        area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
        if area < 4.0:
            continue
        x0, y0 = max(float(x.min()), 0.0), max(float(y.min()), 0.0)
        x1, y1 = min(float(x.max()), float(width)), min(float(y.max()), float(height))
        if x1 <= x0 or y1 <= y0:
            continue
        visible = min(1.0, int(np.count_nonzero(instance[int(y0):int(math.ceil(y1)) + 1, int(x0):int(math.ceil(x1)) + 1]
                                                == item.uid)) / area)
        if visible >= min_visible:
            out.append((item.box_class, item.uid, (x0, y0, x1, y1), visible))
    return out


def apply_weather(image_bgr: np.ndarray, weather: str, rng: np.random.Generator) -> np.ndarray:
    """The image under ``weather`` (``WEATHERS``): haze veils it, rain darkens, veils and streaks it."""
    if weather not in WEATHERS:
        raise ValueError(f"unknown weather {weather!r}; expected one of {', '.join(WEATHERS)}")
    if weather == "clear":
        return image_bgr
    veil = np.array([205, 200, 190], np.float32)
    image = image_bgr.astype(np.float32)
    if weather == "haze":
        amount = float(rng.uniform(0.3, 0.45))
        return np.clip(image * (1 - amount) + veil * amount, 0, 255).astype(np.uint8)
    amount = float(rng.uniform(0.15, 0.25))
    image = image * 0.8 * (1 - amount) + veil * 0.7 * amount
    streaks = np.zeros(image.shape[:2], np.uint8)
    height, width = streaks.shape
    slant = float(rng.uniform(-0.3, 0.3))
    for _ in range(int(width * height / 1500)):
        x, y = float(rng.uniform(0, width)), float(rng.uniform(0, height))
        length = float(rng.uniform(8, 22))
        cv2.line(streaks, (int(x), int(y)), (int(x + slant * length), int(y + length)), 255, 1, cv2.LINE_AA)
    alpha = (streaks.astype(np.float32) / 255.0 * 0.35)[..., None]
    image = image * (1 - alpha) + 220.0 * alpha
    return np.clip(image, 0, 255).astype(np.uint8)


def ground_footprint(camera: CameraModel, pose: np.ndarray, max_range_m: float = 60.0, per_side: int = 16) -> np.ndarray:
    """(N, 2) convex polygon of the ground (z = 0) the image sees, from rays through the image border.

    Border rays that miss the ground, or meet it farther than ``max_range_m`` from the camera's
    foot, are cut at that range (a horizon view sees a band out to the range).
    """
    from vloc_train.data.synth.camera import pixel_rays

    rays = pixel_rays(camera)
    h, w = rays.shape[:2]
    cols = np.linspace(0, w - 1, per_side).round().astype(int)
    rows = np.linspace(0, h - 1, per_side).round().astype(int)
    border = np.vstack([rays[0, cols], rays[rows, w - 1], rays[h - 1, cols[::-1]], rays[rows[::-1], 0]])
    directions = border @ pose[:3, :3].T
    centre = pose[:3, 3]
    points = []
    for d in directions:
        horizontal = math.hypot(d[0], d[1])
        reach = max_range_m
        if d[2] < -1e-9:
            t = -centre[2] / d[2]
            reach = min(max_range_m, t * horizontal)
        if horizontal < 1e-9:
            points.append(centre[:2].copy())
            continue
        points.append(centre[:2] + d[:2] / horizontal * reach)
    hull = cv2.convexHull(np.asarray(points, np.float32))
    return hull.reshape(-1, 2).astype(np.float64)


def footprint_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two convex ground polygons (``cv2.intersectConvexConvex``)."""
    pa, pb = np.asarray(a, np.float32).reshape(-1, 1, 2), np.asarray(b, np.float32).reshape(-1, 1, 2)
    inter, _ = cv2.intersectConvexConvex(pa, pb)
    union = cv2.contourArea(pa) + cv2.contourArea(pb) - inter
    return float(inter / union) if union > 0 else 0.0
