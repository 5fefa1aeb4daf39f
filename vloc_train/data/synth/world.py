"""The synthetic aerial world: a textured, labelled ground plane with objects and markers.

World frame: x east, y north, z up, metres; the ground is the plane z = 0 and the world
covers x, y in [0, extent_m]. The ground is painted once into an orthophoto (colour) and a
class map at ``resolution_m`` per pixel; row 0 of both is the northern edge. Static
objects (cars, benches, trees) are painted into them. Markers and dynamic objects (people,
animals) are drawn analytically by the renderer, so their edges stay sharp at any range
and the dynamic ones can move or vanish between visits.

The layout is a small town on a grid of roads: each block is a plaza (which carries the
markers), a parking lot, a park with a pond, or buildings with yards. Everything is a
function of the seed.

``WorldConfig(structures=True)`` stands the objects up as 3-D solids (``structures.py``):
buildings, cars and benches become boxes, trees a trunk and a crown, and street-lamp poles
line the sidewalks. Such a world keeps the flat world's layout, agents and orthophoto
(roof, car and bench decals show on the solids' tops) except that trees are not painted
on the ground, and its class map holds the ground *under* the solids (pavement under
buildings, road or pavement under cars), so a ray that reaches the ground gets the
ground's class. People and animals whose spot a solid occupies are left out of a visit.
The default (``structures=False``) builds exactly the flat world of earlier versions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from vloc_runtime.formats import Marker

from vloc_train.data.synth import classes as C
from vloc_train.data.synth.markers import MARKER_COUNT, MARKER_SIZES_M, PATTERN_CELLS, SHEET_CELLS
from vloc_train.data.synth.noise import fractal_noise, value_noise
from vloc_train.data.synth.structures import Structures, build_structures, inside_solid


@dataclass(frozen=True)
class WorldConfig:
    """What a world is built from. Same config, same world, bit for bit."""

    seed: int = 0
    extent_m: float = 80.0
    resolution_m: float = 0.02
    block_m: float = 26.0
    road_width_m: float = 6.0
    sidewalk_m: float = 2.0
    people: int | None = None  # default scales with the area
    animals: int | None = None
    structures: bool = False  # 3-D solids (buildings, trees, cars, benches, poles); off = the flat world


@dataclass(frozen=True)
class WorldObject:
    """An object on the ground: a rectangle or ellipse footprint centred at (x, y), long side along yaw."""

    class_id: int
    x: float
    y: float
    yaw_deg: float
    length_m: float
    width_m: float
    shape: str = "rect"  # "rect" or "ellipse"
    colour: tuple[int, int, int] = (128, 128, 128)  # BGR
    index: int = 0

    def footprint(self, vertices: int = 24) -> np.ndarray:
        """(N, 3) world points around the footprint, counter-clockwise, z = 0."""
        half_l, half_w = self.length_m / 2.0, self.width_m / 2.0
        if self.shape == "ellipse":
            angles = np.linspace(0.0, 2.0 * math.pi, vertices, endpoint=False)
            local = np.column_stack([half_l * np.cos(angles), half_w * np.sin(angles)])
        else:
            per_side = max(1, vertices // 4)
            t = np.linspace(-1.0, 1.0, per_side, endpoint=False)
            local = np.vstack([
                np.column_stack([np.full_like(t, half_l), t * half_w]),
                np.column_stack([-t * half_l, np.full_like(t, half_w)]),
                np.column_stack([np.full_like(t, -half_l), -t * half_w]),
                np.column_stack([t * half_l, np.full_like(t, -half_w)]),
            ])
        yaw = math.radians(self.yaw_deg)
        rotation = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        planar = local @ rotation.T + np.array([self.x, self.y])
        return np.column_stack([planar, np.zeros(len(planar))])

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        local_x, local_y = self.local(x, y)
        u, v = local_x / (self.length_m / 2.0), local_y / (self.width_m / 2.0)
        if self.shape == "ellipse":
            return u * u + v * v <= 1.0
        return (np.abs(u) <= 1.0) & (np.abs(v) <= 1.0)

    def local(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        yaw = math.radians(self.yaw_deg)
        dx, dy = x - self.x, y - self.y
        return dx * math.cos(yaw) + dy * math.sin(yaw), -dx * math.sin(yaw) + dy * math.cos(yaw)


@dataclass(frozen=True)
class Agent:
    """A dynamic object's home: each visit it appears (or not) somewhere around here."""

    class_id: int
    x: float
    y: float
    length_m: float
    width_m: float
    colour: tuple[int, int, int]
    roam_m: float
    index: int


@dataclass
class Block:
    x0: float
    y0: float
    x1: float
    y1: float
    use: str

    @property
    def centre(self) -> tuple[float, float]:
        return (self.x0 + self.x1) / 2.0, (self.y0 + self.y1) / 2.0


# Texture parameters per class, RGB: two colours mixed by large-scale noise, multiplicative
# medium-scale contrast, additive fine grain.
_TEXTURE = {
    C.SKY: ((150, 190, 230), (150, 190, 230), 0.0, 0.0),
    C.ROAD: ((78, 78, 82), (98, 96, 94), 0.18, 26.0),
    C.GRASS: ((70, 125, 45), (120, 150, 60), 0.30, 30.0),
    C.BUILDING: ((150, 80, 65), (120, 110, 105), 0.12, 16.0),
    C.WATER: ((35, 70, 110), (45, 95, 120), 0.10, 8.0),
    C.TREE: ((30, 80, 30), (60, 105, 35), 0.35, 30.0),
    C.PAVEMENT: ((170, 165, 155), (150, 145, 140), 0.14, 22.0),
    C.CAR: ((120, 120, 120), (120, 120, 120), 0.02, 4.0),
    C.PERSON: ((100, 100, 100), (100, 100, 100), 0.0, 0.0),
    C.BENCH: ((120, 80, 45), (140, 95, 55), 0.10, 10.0),
    C.ANIMAL: ((110, 90, 70), (110, 90, 70), 0.0, 0.0),
    C.MARKER: ((255, 255, 255), (255, 255, 255), 0.0, 0.0),
}

_CAR_COLOURS_BGR = ((40, 40, 200), (200, 200, 200), (30, 30, 30), (160, 90, 20), (240, 240, 240),
                    (60, 160, 200), (90, 90, 90), (30, 110, 30), (20, 20, 120), (170, 150, 140))
_CLOTHES_BGR = ((50, 50, 200), (200, 80, 30), (40, 160, 220), (30, 30, 30), (220, 220, 220),
                (120, 40, 120), (60, 140, 60), (20, 90, 200))
_FUR_BGR = ((40, 70, 120), (30, 30, 35), (150, 170, 190), (70, 110, 160))


class World:
    """A built world. Use :func:`build_world` (cached) rather than the constructor."""

    def __init__(self, config: WorldConfig):
        self.config = config
        self.extent_m = float(config.extent_m)
        self.resolution_m = float(config.resolution_m)
        self.size_px = int(round(self.extent_m / self.resolution_m))
        if self.size_px < 64 or self.size_px > 16000:
            raise ValueError(f"world of {self.size_px} px a side: choose extent_m / resolution_m in 64..16000")
        root = np.random.SeedSequence([int(config.seed), 31337])
        self._seeds = root.spawn(8)
        self.class_map = np.full((self.size_px, self.size_px), C.GRASS, np.uint8)
        self.blocks: list[Block] = []
        self.static_objects: list[WorldObject] = []
        self.markers: list[Marker] = []
        self.agents: list[Agent] = []
        self._parking_rows: list[tuple[float, float, float]] = []  # (x, y, width) of each bay
        self._buildings: list[tuple[float, float, float, float, float, bool]] = []  # box, roof look, ridge axis
        self.structures: Structures | None = None
        self._ground_classes: np.ndarray | None = None
        self._layout()
        self.orthophoto = self._paint()
        self.pyramid = self._build_pyramid()
        self._place_agents()
        if config.structures:
            self._stand_up()

    # ----- coordinates -------------------------------------------------------------------
    def to_px(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """World metres to continuous orthophoto pixel coordinates (col, row); centres at integers."""
        return (np.asarray(x) / self.resolution_m - 0.5, (self.extent_m - np.asarray(y)) / self.resolution_m - 0.5)

    def _poly_px(self, points_xy: np.ndarray) -> np.ndarray:
        col, row = self.to_px(points_xy[:, 0], points_xy[:, 1])
        return np.round(np.column_stack([col, row]) * 16).astype(np.int32)  # 4 bits sub-pixel

    def class_at(self, x: float, y: float) -> int:
        last = self.size_px - 1
        col = min(max(int(round(float(x) / self.resolution_m - 0.5)), 0), last)
        row = min(max(int(round((self.extent_m - float(y)) / self.resolution_m - 0.5)), 0), last)
        return int(self.class_map[row, col])

    def dominant_class(self, x: float, y: float, radius_m: float) -> int:
        """The most common ground class in a square of half-side ``radius_m`` (hard negatives use it)."""
        col, row = self.to_px(x, y)
        half = max(1, int(radius_m / self.resolution_m))
        step = max(1, half // 16)
        r0, r1 = int(max(0, row - half)), int(min(self.size_px, row + half))
        c0, c1 = int(max(0, col - half)), int(min(self.size_px, col + half))
        patch = self.class_map[r0:r1:step, c0:c1:step]
        if patch.size == 0:
            return C.GRASS
        return int(np.bincount(patch.reshape(-1), minlength=len(C.CLASS_NAMES)).argmax())

    def marker_block(self) -> Block:
        return next(block for block in self.blocks if block.use == "plaza")

    # ----- layout -------------------------------------------------------------------------
    def _fill(self, points_xy: np.ndarray, class_id: int) -> None:
        cv2.fillPoly(self.class_map, [self._poly_px(points_xy)], int(class_id), lineType=cv2.LINE_8, shift=4)

    def _fill_rect(self, x0: float, y0: float, x1: float, y1: float, class_id: int) -> None:
        self._fill(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]), class_id)

    def _layout(self) -> None:
        rng = np.random.default_rng(self._seeds[0])
        cfg = self.config
        count = max(1, int(round(self.extent_m / cfg.block_m)))
        edges = np.linspace(0.0, self.extent_m, count + 1)
        jitter = (self.extent_m / count) * 0.12
        inner = edges[1:-1] + rng.uniform(-jitter, jitter, size=count - 1)
        xs = np.concatenate([[0.0], inner, [self.extent_m]])
        inner = edges[1:-1] + rng.uniform(-jitter, jitter, size=count - 1)
        ys = np.concatenate([[0.0], inner, [self.extent_m]])
        half_road = cfg.road_width_m / 2.0
        cells = [(i, j) for j in range(count) for i in range(count)]
        centre_cell = min(cells, key=lambda ij: abs(ij[0] - (count - 1) / 2) + abs(ij[1] - (count - 1) / 2) + 0.01 * ij[0])
        others = [cell for cell in cells if cell != centre_cell]
        order = rng.permutation(len(others))
        cycle = ["buildings", "park", "parking", "buildings", "park", "buildings", "parking", "buildings"]
        assignment = {centre_cell: "plaza"}
        for rank, index in enumerate(order):
            assignment[others[index]] = cycle[rank % len(cycle)]
        for (i, j) in cells:
            margin_x0 = half_road + cfg.sidewalk_m if i > 0 else 0.5
            margin_x1 = half_road + cfg.sidewalk_m if i < count - 1 else 0.5
            margin_y0 = half_road + cfg.sidewalk_m if j > 0 else 0.5
            margin_y1 = half_road + cfg.sidewalk_m if j < count - 1 else 0.5
            self.blocks.append(Block(xs[i] + margin_x0, ys[j] + margin_y0, xs[i + 1] - margin_x1,
                                     ys[j + 1] - margin_y1, assignment[(i, j)]))
        # Sidewalks, then roads over them.
        for x in xs[1:-1]:
            self._fill_rect(x - half_road - cfg.sidewalk_m, 0, x + half_road + cfg.sidewalk_m, self.extent_m, C.PAVEMENT)
        for y in ys[1:-1]:
            self._fill_rect(0, y - half_road - cfg.sidewalk_m, self.extent_m, y + half_road + cfg.sidewalk_m, C.PAVEMENT)
        self._roads_x = list(xs[1:-1])
        self._roads_y = list(ys[1:-1])
        for x in self._roads_x:
            self._fill_rect(x - half_road, 0, x + half_road, self.extent_m, C.ROAD)
        for y in self._roads_y:
            self._fill_rect(0, y - half_road, self.extent_m, y + half_road, C.ROAD)
        for block in self.blocks:
            getattr(self, f"_layout_{block.use}")(block, rng)
        self._place_roadside_cars(rng)

    def _layout_plaza(self, block: Block, rng: np.random.Generator) -> None:
        self._fill_rect(block.x0, block.y0, block.x1, block.y1, C.PAVEMENT)
        # Flower beds at the corners, benches along the edges, markers on a jittered grid.
        bed = 1.6
        for cx, cy in ((block.x0 + bed, block.y0 + bed), (block.x1 - bed, block.y1 - bed)):
            self._fill(_circle(cx, cy, bed * 0.9), C.GRASS)
            self._add_tree(cx, cy, bed * rng.uniform(0.7, 0.95), rng)
        width, height = block.x1 - block.x0, block.y1 - block.y0
        for k in range(4):
            t = (k + 0.5) / 4
            self._add_static(C.BENCH, block.x0 + t * width, block.y1 - 0.7, 0.0, 1.8, 0.5, rng)
            self._add_static(C.BENCH, block.x0 + 0.7, block.y0 + t * height, 90.0, 1.8, 0.5, rng)
        columns = 4
        rows = int(math.ceil(MARKER_COUNT / columns))
        slots = [(c, r) for r in range(rows) for c in range(columns)]
        chosen = sorted(rng.permutation(len(slots))[:MARKER_COUNT].tolist())
        marker_ids = rng.permutation(MARKER_COUNT)
        span_x0, span_x1 = block.x0 + 3.0, block.x1 - 3.0
        span_y0, span_y1 = block.y0 + 3.0, block.y1 - 3.0
        for marker_id, slot_index in zip(marker_ids, chosen):
            c, r = slots[slot_index]
            cx = span_x0 + (c + 0.5) / columns * (span_x1 - span_x0) + rng.uniform(-0.5, 0.5)
            cy = span_y0 + (r + 0.5) / rows * (span_y1 - span_y0) + rng.uniform(-0.5, 0.5)
            self.markers.append(Marker(int(marker_id), round(float(cx), 4), round(float(cy), 4), 0.0,
                                       MARKER_SIZES_M[int(marker_id)], round(float(rng.uniform(0, 360)), 3)))
        self.markers.sort(key=lambda m: m.id)

    def _layout_parking(self, block: Block, rng: np.random.Generator) -> None:
        self._fill_rect(block.x0, block.y0, block.x1, block.y1, C.PAVEMENT)
        slot_w, slot_l = 2.5, 5.0
        y = block.y0 + 1.0
        while y + slot_l <= block.y1 - 1.0:
            x = block.x0 + 1.0
            while x + slot_w <= block.x1 - 1.0:
                self._parking_rows.append((x, y, slot_w))
                if rng.random() < 0.65:
                    self._add_car(x + slot_w / 2 + rng.uniform(-0.15, 0.15), y + slot_l / 2 + rng.uniform(-0.2, 0.2),
                                  90.0 + rng.uniform(-4, 4) + (180 if rng.random() < 0.5 else 0), rng)
                x += slot_w
            # Bays come in back-to-back pairs of rows with a 6 m driving aisle after each pair.
            y += slot_l + (6.0 if ((y - block.y0) // (slot_l + 6.0)) % 2 == 0 else 0.0)

    def _layout_park(self, block: Block, rng: np.random.Generator) -> None:
        cx, cy = block.centre
        radius = 0.3 * min(block.x1 - block.x0, block.y1 - block.y0)
        angles = np.linspace(0, 2 * math.pi, 48, endpoint=False)
        wobble = 1.0 + 0.25 * np.sin(angles * 2 + rng.uniform(0, 6)) + 0.12 * np.sin(angles * 5 + rng.uniform(0, 6))
        pond = np.column_stack([cx + radius * wobble * np.cos(angles) * 1.2, cy + radius * wobble * np.sin(angles) * 0.8])
        self._fill(pond, C.WATER)
        # A footpath ring around the pond.
        path = np.column_stack([cx + (radius * wobble * 1.2 + 1.6) * np.cos(angles) * 1.2,
                                cy + (radius * wobble * 1.2 + 1.6) * np.sin(angles) * 0.8])
        cv2.polylines(self.class_map, [self._poly_px(path)], True, C.PAVEMENT,
                      thickness=max(1, int(1.2 / self.resolution_m)), lineType=cv2.LINE_8, shift=4)
        for _ in range(int((block.x1 - block.x0) * (block.y1 - block.y0) / 40)):
            x, y = rng.uniform(block.x0 + 1.5, block.x1 - 1.5), rng.uniform(block.y0 + 1.5, block.y1 - 1.5)
            if self.class_at(x, y) == C.GRASS:
                self._add_tree(x, y, rng.uniform(1.2, 2.6), rng)
        for _ in range(3):
            angle = rng.uniform(0, 2 * math.pi)
            distance = radius * 1.45 + 2.6
            self._add_static(C.BENCH, cx + distance * math.cos(angle) * 1.2, cy + distance * math.sin(angle) * 0.8,
                             math.degrees(angle) + 90, 1.8, 0.5, rng)

    def _layout_buildings(self, block: Block, rng: np.random.Generator) -> None:
        width, height = block.x1 - block.x0, block.y1 - block.y0
        split_vertical = width >= height
        count = 2 if min(width, height) > 10 else 1
        for k in range(count):
            if split_vertical:
                x0 = block.x0 + k * width / count + 1.5
                x1 = block.x0 + (k + 1) * width / count - 1.5
                y0, y1 = block.y0 + rng.uniform(1.5, 4.0), block.y1 - rng.uniform(1.5, 4.0)
            else:
                y0 = block.y0 + k * height / count + 1.5
                y1 = block.y0 + (k + 1) * height / count - 1.5
                x0, x1 = block.x0 + rng.uniform(1.5, 4.0), block.x1 - rng.uniform(1.5, 4.0)
            self._fill_rect(x0 - 1.0, y0 - 1.0, x1 + 1.0, y1 + 1.0, C.PAVEMENT)
            self._fill_rect(x0, y0, x1, y1, C.BUILDING)
            self._buildings.append((x0, y0, x1, y1, float(rng.uniform(0, 1)), bool(rng.random() < 0.5)))
        # Yards: trees on the grass left over.
        for _ in range(int(width * height / 90)):
            x, y = rng.uniform(block.x0 + 1.0, block.x1 - 1.0), rng.uniform(block.y0 + 1.0, block.y1 - 1.0)
            if self.class_at(x, y) == C.GRASS and self.dominant_class(x, y, 1.5) == C.GRASS:
                self._add_tree(x, y, rng.uniform(0.9, 1.8), rng)

    def _place_roadside_cars(self, rng: np.random.Generator) -> None:
        lane = self.config.road_width_m / 4.0
        for x in self._roads_x:
            for y in np.arange(4.0, self.extent_m - 4.0, 7.0):
                if rng.random() < 0.25 and self.class_at(x - lane, y) == C.ROAD and self._clear_of_crossings(x, y):
                    self._add_car(x - lane + rng.uniform(-0.2, 0.2), y + rng.uniform(-1, 1), 90 + rng.uniform(-3, 3), rng)
        for y in self._roads_y:
            for x in np.arange(4.0, self.extent_m - 4.0, 7.0):
                if rng.random() < 0.25 and self.class_at(x, y + lane) == C.ROAD and self._clear_of_crossings(x, y):
                    self._add_car(x + rng.uniform(-1, 1), y + lane + rng.uniform(-0.2, 0.2), rng.uniform(-3, 3), rng)

    def _clear_of_crossings(self, x: float, y: float) -> bool:
        reach = self.config.road_width_m / 2 + 4.0
        return all(abs(x - rx) > reach for rx in self._roads_x) or all(abs(y - ry) > reach for ry in self._roads_y)

    def _add_static(self, class_id: int, x: float, y: float, yaw: float, length: float, width: float,
                    rng: np.random.Generator, shape: str = "rect", colour: tuple[int, int, int] = (0, 0, 0)) -> None:
        self.static_objects.append(WorldObject(class_id, round(float(x), 4), round(float(y), 4), round(float(yaw) % 360, 3),
                                               float(length), float(width), shape, colour, len(self.static_objects)))

    def _add_car(self, x: float, y: float, yaw: float, rng: np.random.Generator) -> None:
        colour = _CAR_COLOURS_BGR[int(rng.integers(len(_CAR_COLOURS_BGR)))]
        self._add_static(C.CAR, x, y, yaw, rng.uniform(4.0, 4.7), rng.uniform(1.75, 1.95), rng, "rect", colour)

    def _add_tree(self, x: float, y: float, radius: float, rng: np.random.Generator) -> None:
        self._add_static(C.TREE, x, y, rng.uniform(0, 360), 2 * radius, 2 * radius * rng.uniform(0.85, 1.0), rng, "ellipse")

    # ----- 3-D solids -------------------------------------------------------------------------
    def _stand_up(self) -> None:
        """Build the solids; the class map becomes the ground under them (see the module docstring)."""
        poles = self._pole_positions()
        rng = np.random.default_rng(self._seeds[3])
        rectangles = [(x0, y0, x1, y1) for (x0, y0, x1, y1, _, _) in self._buildings]
        self.structures = build_structures(rng, rectangles, self.static_objects, poles)
        ground = self._ground_classes
        ground[ground == C.BUILDING] = C.PAVEMENT  # each building stands on a 1 m pavement apron
        self.class_map = ground
        self._ground_classes = None

    def _pole_positions(self) -> list[tuple[float, float]]:
        """Street lamps on the sidewalks, 0.6 m from the kerb every 12 m, staggered, clear of crossings and objects."""
        from vloc_train.data.synth.structures import POLE_SPACING_M

        half_road = self.config.road_width_m / 2.0
        offset = half_road + 0.6
        reach = half_road + self.config.sidewalk_m + 1.0
        candidates = []
        for x in self._roads_x:
            for side, start in ((-1.0, POLE_SPACING_M / 2), (1.0, POLE_SPACING_M)):
                for y in np.arange(start, self.extent_m - 2.0, POLE_SPACING_M):
                    if all(abs(y - ry) > reach for ry in self._roads_y):
                        candidates.append((x + side * offset, float(y)))
        for y in self._roads_y:
            for side, start in ((-1.0, POLE_SPACING_M / 2), (1.0, POLE_SPACING_M)):
                for x in np.arange(start, self.extent_m - 2.0, POLE_SPACING_M):
                    if all(abs(x - rx) > reach for rx in self._roads_x):
                        candidates.append((float(x), y + side * offset))
        poles = []
        for (x, y) in candidates:
            clear = all(math.hypot(x - o.x, y - o.y) > 0.5 * max(o.length_m, o.width_m) + 0.5
                        for o in self.static_objects)
            clear &= all(math.hypot(x - m.x, y - m.y) > m.size_m + 0.5 for m in self.markers)
            if clear and 1.0 < x < self.extent_m - 1.0 and 1.0 < y < self.extent_m - 1.0:
                poles.append((round(float(x), 4), round(float(y), 4)))
        return poles

    # ----- painting -------------------------------------------------------------------------
    def _paint(self) -> np.ndarray:
        n = self.size_px
        rng = np.random.default_rng(self._seeds[1])
        px_per_m = 1.0 / self.resolution_m
        if self.config.structures:
            self._ground_classes = self.class_map.copy()
        # Objects go into the class map first so colours and classes agree pixel for pixel.
        # Standing trees are solids with their own texture: no canopy on the ground below them.
        for obj in self._painted_objects():
            cv2.fillPoly(self.class_map, [self._poly_px(obj.footprint(32)[:, :2])], int(obj.class_id),
                         lineType=cv2.LINE_8, shift=4)
        coarse = fractal_noise(rng, n, n, largest_px=12.0 * px_per_m, smallest_px=1.5 * px_per_m, persistence=0.55)
        medium = fractal_noise(rng, n, n, largest_px=0.8 * px_per_m, smallest_px=2.0, persistence=0.7)
        fine = value_noise(rng, n, n, 1.0)
        classes = range(len(C.CLASS_NAMES))
        colour_a = np.array([_TEXTURE[k][0][::-1] for k in classes], np.float32)  # BGR
        colour_b = np.array([_TEXTURE[k][1][::-1] for k in classes], np.float32)
        contrast = np.array([_TEXTURE[k][2] for k in classes], np.float32)
        grain = np.array([_TEXTURE[k][3] for k in classes], np.float32)
        image = np.empty((n, n, 3), np.uint8)
        for r0 in range(0, n, 1024):
            r1 = min(n, r0 + 1024)
            cls = self.class_map[r0:r1]
            mix = coarse[r0:r1] * 0.5 + 0.5
            gain = _lookup(contrast, cls) * medium[r0:r1] + 1.0
            speckle = _lookup(grain, cls) * fine[r0:r1]
            for channel in range(3):
                low = _lookup(colour_a[:, channel], cls)
                value = (_lookup(colour_b[:, channel], cls) - low) * mix + low
                value *= gain
                value += speckle
                image[r0:r1, :, channel] = cv2.convertScaleAbs(value)
        del coarse, medium, fine
        self._paint_details(image, rng)
        for obj in self._painted_objects():
            self._paint_object(image, obj, rng)
        return image

    def _painted_objects(self) -> list[WorldObject]:
        if not self.config.structures:
            return self.static_objects
        return [obj for obj in self.static_objects if obj.class_id != C.TREE]

    def _paint_details(self, image: np.ndarray, rng: np.random.Generator) -> None:
        """Structure that gives features something to hold on to: lane marks, slabs, roofs, litter."""
        px = 1.0 / self.resolution_m
        n = self.size_px
        white = (235, 235, 235)
        dash = 3.0
        mark_thickness = max(1, int(round(0.15 * px)))
        for x in self._roads_x:
            for y in np.arange(0.0, self.extent_m, 2 * dash):
                self._line(image, (x, y), (x, y + dash), white, mark_thickness, only=C.ROAD)
        for y in self._roads_y:
            for x in np.arange(0.0, self.extent_m, 2 * dash):
                self._line(image, (x, y), (x + dash, y), white, mark_thickness, only=C.ROAD)
        for (x, y, slot_w) in self._parking_rows:
            self._line(image, (x, y), (x, y + 5.0), white, mark_thickness, only=C.PAVEMENT)
            self._line(image, (x + slot_w, y), (x + slot_w, y + 5.0), white, mark_thickness, only=C.PAVEMENT)
        # Roofs: tiles or gravel with vents and a ridge, one look per building.
        for (x0, y0, x1, y1, tone, along_x) in self._buildings:
            c0, r1 = self.to_px(x0, y0)
            c1, r0 = self.to_px(x1, y1)
            c0, c1, r0, r1 = int(c0), int(c1) + 1, int(r0), int(r1) + 1
            crop = image[r0:r1, c0:c1]
            classes = self.class_map[r0:r1, c0:c1] == C.BUILDING
            if tone < 0.5:
                period = max(2, int(round(0.3 * px)))
                index = np.arange(crop.shape[0])[:, None] if along_x else np.arange(crop.shape[1])[None, :]
                shade = np.broadcast_to(1.0 - 0.25 * ((index % period) < max(1, period // 4)), classes.shape)
                tint = np.array([0.9, 0.95, 1.15]) if tone < 0.25 else np.ones(3)
                crop[classes] = np.clip(crop[classes] * shade[classes][:, None] * tint, 0, 255).astype(np.uint8)
            else:
                gray = crop[classes].mean(axis=1, keepdims=True)
                crop[classes] = np.clip(0.35 * crop[classes] + 0.65 * gray + 10, 0, 255).astype(np.uint8)
            ridge = max(1, int(round(0.25 * px)))
            if along_x:
                ym = (y0 + y1) / 2
                self._line(image, (x0, ym), (x1, ym), (60, 60, 70), ridge, only=C.BUILDING)
            else:
                xm = (x0 + x1) / 2
                self._line(image, (xm, y0), (xm, y1), (60, 60, 70), ridge, only=C.BUILDING)
            for _ in range(int((x1 - x0) * (y1 - y0) / 25)):
                vx, vy = rng.uniform(x0 + 0.8, x1 - 0.8), rng.uniform(y0 + 0.8, y1 - 0.8)
                side = rng.uniform(0.3, 0.9)
                shade = int(rng.integers(40, 220))
                self._rect(image, vx, vy, side, side, (shade, shade, shade), only=C.BUILDING)
        # Pavement slabs, road patches and cracks, leaves and stones on the grass.
        slab = 0.6 * px
        if slab >= 3:
            offsets = np.arange(0, n, slab)
            seam = (np.zeros(n, bool))
            seam[np.round(offsets).astype(int).clip(0, n - 1)] = True
            # Seams are whole rows and columns: darken them where the ground is pavement.
            pavement = self.class_map == C.PAVEMENT
            for axis_rows in (True, False):
                lines = np.nonzero(seam)[0]
                if axis_rows:
                    block = image[lines]
                    block[pavement[lines]] = (block[pavement[lines]] * 0.78).astype(np.uint8)
                    image[lines] = block
                else:
                    block = image[:, lines]
                    block[pavement[:, lines]] = (block[pavement[:, lines]] * 0.78).astype(np.uint8)
                    image[:, lines] = block
        area = self.extent_m * self.extent_m
        for _ in range(int(area * 1.2)):
            x, y = rng.uniform(0, self.extent_m, size=2)
            cls = self.class_at(x, y)
            if cls == C.GRASS:
                colour = (200, 220, 230) if rng.random() < 0.3 else (30, 60 + int(rng.integers(60)), 40)
                self._disc(image, x, y, rng.uniform(0.03, 0.1), colour, only=C.GRASS)
            elif cls == C.ROAD and rng.random() < 0.4:
                end = (x + rng.uniform(-1, 1), y + rng.uniform(-1, 1))
                self._line(image, (x, y), end, (45, 45, 48), max(1, int(0.03 * px)), only=C.ROAD)
            elif cls == C.PAVEMENT and rng.random() < 0.5:
                shade = int(rng.integers(60, 140))
                self._disc(image, x, y, rng.uniform(0.04, 0.15), (shade, shade, shade + 10), only=C.PAVEMENT)

    def _paint_object(self, image: np.ndarray, obj: WorldObject, rng: np.random.Generator) -> None:
        cols, rows = self.to_px(obj.footprint(32)[:, 0], obj.footprint(32)[:, 1])
        c0, c1 = int(max(0, cols.min() - 2)), int(min(self.size_px, cols.max() + 3))
        r0, r1 = int(max(0, rows.min() - 2)), int(min(self.size_px, rows.max() + 3))
        if c1 <= c0 or r1 <= r0:
            return
        cc, rr = np.meshgrid(np.arange(c0, c1), np.arange(r0, r1))
        x = (cc + 0.5) * self.resolution_m
        y = self.extent_m - (rr + 0.5) * self.resolution_m
        inside = self.class_map[r0:r1, c0:c1] == obj.class_id
        lx, ly = obj.local(x, y)
        u, v = lx / (obj.length_m / 2), ly / (obj.width_m / 2)
        crop = image[r0:r1, c0:c1]
        if obj.class_id == C.CAR:
            body = np.array(obj.colour, np.float32)
            colour = np.broadcast_to(body, crop.shape).copy()
            windows = ((np.abs(u - 0.35) < 0.12) | (np.abs(u + 0.45) < 0.08)) & (np.abs(v) < 0.8)
            roof = (np.abs(u + 0.05) < 0.28) & (np.abs(v) < 0.75)
            colour[windows] = (35, 30, 30)
            colour[roof] = np.clip(body * 1.15 + 12, 0, 255)
            lights = (u > 0.93) & (np.abs(v) > 0.55)
            colour[lights] = (200, 240, 250)
            colour *= (1.0 - 0.25 * np.clip(np.abs(v) - 0.8, 0, 1) / 0.2)[..., None]
            crop[inside] = np.clip(colour[inside] + rng.normal(0, 3, size=(int(inside.sum()), 3)), 0, 255).astype(np.uint8)
        elif obj.class_id == C.TREE:
            radius = np.sqrt(u * u + v * v)
            leaves = value_noise(rng, r1 - r0, c1 - c0, max(2.0, 0.12 / self.resolution_m))
            clumps = value_noise(rng, r1 - r0, c1 - c0, max(2.0, 0.45 / self.resolution_m))
            shade = (0.55 + 0.45 * np.clip(1 - radius, 0, 1) ** 0.5) * (1 + 0.25 * leaves + 0.2 * clumps)
            base = np.array([35, 95, 40], np.float32) * rng.uniform(0.8, 1.2, 3)
            colour = base[None, None, :] * shade[..., None]
            crop[inside] = np.clip(colour[inside], 0, 255).astype(np.uint8)
        elif obj.class_id == C.BENCH:
            slats = (np.floor((v + 1) * 2.5) % 2 == 0)
            colour = np.where(slats[..., None], np.array([45, 85, 130], np.float32), np.array([30, 60, 95], np.float32))
            legs = np.abs(np.abs(u) - 0.8) < 0.06
            colour[legs] = (40, 40, 40)
            crop[inside] = colour[inside].astype(np.uint8)

    def _line(self, image: np.ndarray, a: tuple[float, float], b: tuple[float, float], colour: tuple[int, int, int],
              thickness: int, only: int) -> None:
        def draw(canvas: np.ndarray, to_px) -> None:
            (p, q) = to_px(np.array([a, b]))
            cv2.line(canvas, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), colour, thickness, cv2.LINE_AA, 4)
        self._masked_draw(image, only, np.array([a, b]), thickness, draw)

    def _disc(self, image: np.ndarray, x: float, y: float, radius: float, colour: tuple[int, int, int], only: int) -> None:
        def draw(canvas: np.ndarray, to_px) -> None:
            centre = to_px(np.array([[x, y]]))[0]
            cv2.circle(canvas, (int(centre[0]), int(centre[1])), max(8, int(radius / self.resolution_m * 16)),
                       colour, -1, cv2.LINE_AA, 4)
        self._masked_draw(image, only, np.array([[x, y]]), int(radius / self.resolution_m) + 2, draw)

    def _rect(self, image: np.ndarray, x: float, y: float, w: float, h: float, colour: tuple[int, int, int], only: int) -> None:
        corners = np.array([[x - w / 2, y - h / 2], [x + w / 2, y - h / 2], [x + w / 2, y + h / 2], [x - w / 2, y + h / 2]])
        self._masked_draw(image, only, corners, 2,
                          lambda canvas, to_px: cv2.fillPoly(canvas, [to_px(corners)], colour, cv2.LINE_AA, 4))

    def _masked_draw(self, image: np.ndarray, only: int, points_xy: np.ndarray, pad_px: int, draw) -> None:
        """Draw on a small crop, then keep the result only where the class map says ``only``."""
        cols, rows = self.to_px(points_xy[:, 0], points_xy[:, 1])
        c0, c1 = int(max(0, cols.min() - pad_px - 2)), int(min(self.size_px, cols.max() + pad_px + 3))
        r0, r1 = int(max(0, rows.min() - pad_px - 2)), int(min(self.size_px, rows.max() + pad_px + 3))
        if c1 <= c0 or r1 <= r0:
            return
        canvas = image[r0:r1, c0:c1].copy()
        offset = np.array([c0 * 16, r0 * 16], np.int32)
        draw(canvas, lambda points: self._poly_px(points) - offset)
        keep = self.class_map[r0:r1, c0:c1] == only
        image[r0:r1, c0:c1][keep] = canvas[keep]

    def _build_pyramid(self) -> list[np.ndarray]:
        levels = [self.orthophoto]
        while min(levels[-1].shape[:2]) > 128 and len(levels) < 7:
            levels.append(cv2.pyrDown(levels[-1]))
        return levels

    # ----- dynamic objects ----------------------------------------------------------------
    def _place_agents(self) -> None:
        rng = np.random.default_rng(self._seeds[2])
        area = self.extent_m * self.extent_m
        people = self.config.people if self.config.people is not None else int(area / 110)
        animals = self.config.animals if self.config.animals is not None else int(area / 400)
        plaza = self.marker_block()
        for index in range(people + animals):
            is_person = index < people
            for _ in range(50):
                if is_person and rng.random() < 0.45:
                    x, y = rng.uniform(plaza.x0, plaza.x1), rng.uniform(plaza.y0, plaza.y1)
                else:
                    x, y = rng.uniform(1, self.extent_m - 1), rng.uniform(1, self.extent_m - 1)
                if self.class_at(x, y) in (C.PAVEMENT, C.GRASS):
                    break
            if is_person:
                colour = _CLOTHES_BGR[int(rng.integers(len(_CLOTHES_BGR)))]
                self.agents.append(Agent(C.PERSON, float(x), float(y), rng.uniform(0.5, 0.6), rng.uniform(0.3, 0.4),
                                         colour, 3.0, index))
            else:
                colour = _FUR_BGR[int(rng.integers(len(_FUR_BGR)))]
                self.agents.append(Agent(C.ANIMAL, float(x), float(y), rng.uniform(0.7, 1.0), rng.uniform(0.25, 0.35),
                                         colour, 5.0, index))

    def dynamic_objects(self, visit: int) -> list[WorldObject]:
        """Where the people and animals are on ``visit``: each moves, and some are absent."""
        cache = self.__dict__.setdefault("_visit_cache", {})
        if visit not in cache:
            if len(cache) > 64:
                cache.clear()
            cache[visit] = self._dynamic_objects(visit)
        return list(cache[visit])

    def _dynamic_objects(self, visit: int) -> list[WorldObject]:
        rng = np.random.default_rng(np.random.SeedSequence([int(self.config.seed), 4242, int(visit)]))
        count = len(self.agents)
        present = rng.random(count) < 0.75
        roam = np.array([agent.roam_m for agent in self.agents])
        offsets = rng.normal(0.0, 1.0, size=(count, 2)) * roam[:, None]
        yaws = rng.uniform(0.0, 360.0, size=count)
        homes = np.array([(agent.x, agent.y) for agent in self.agents]).reshape(-1, 2)
        positions = np.clip(homes + offsets, 0.5, self.extent_m - 0.5)
        col, row = self.to_px(positions[:, 0], positions[:, 1])
        last = self.size_px - 1
        ground = self.class_map[np.clip(np.round(row), 0, last).astype(int), np.clip(np.round(col), 0, last).astype(int)]
        walkable = np.isin(ground, (C.PAVEMENT, C.GRASS, C.ROAD))
        if self.structures is not None:
            # Nobody stands inside a wall, a car or a trunk.
            walkable &= ~inside_solid(self, np.column_stack([positions, np.full(count, 0.01)]), margin_m=0.3)
        objects: list[WorldObject] = []
        for index in np.nonzero(present & walkable)[0]:
            agent = self.agents[index]
            objects.append(WorldObject(agent.class_id, round(float(positions[index, 0]), 4),
                                       round(float(positions[index, 1]), 4), round(float(yaws[index]), 3),
                                       agent.length_m, agent.width_m, "ellipse", agent.colour, agent.index))
        return objects


def _lookup(table: np.ndarray, classes: np.ndarray) -> np.ndarray:
    """Per-pixel value of a per-class table (cv2.LUT: far faster than fancy indexing)."""
    full = np.zeros(256, np.float32)
    full[: len(table)] = table
    return cv2.LUT(classes, full)


def _circle(cx: float, cy: float, radius: float, vertices: int = 32) -> np.ndarray:
    angles = np.linspace(0, 2 * math.pi, vertices, endpoint=False)
    return np.column_stack([cx + radius * np.cos(angles), cy + radius * np.sin(angles)])


@lru_cache(maxsize=3)
def build_world(config: WorldConfig = WorldConfig()) -> World:
    """The world for ``config``, built once per process."""
    return World(config)


def sheet_geometry(marker: Marker) -> tuple[float, float]:
    """(half side of the black square, half side of the printed sheet) in metres."""
    half = marker.size_m / 2.0
    return half, half * SHEET_CELLS / PATTERN_CELLS


__all__ = ["WorldConfig", "World", "WorldObject", "Agent", "Block", "build_world", "sheet_geometry"]
