"""3-D solids standing on the synthetic ground: what they are, exact ray intersection, the true surface.

A world built with ``WorldConfig(structures=True)`` stands its objects up (without it the
world stays flat and nothing here is used):

- **buildings**: boxes over their footprints, 4-15 m tall (class ``building``);
- **cars**: a body box (0-0.85 m) over the footprint plus a cabin box up to 1.45-1.6 m
  (class ``car``);
- **benches**: boxes 0.45 m tall over the footprint (class ``bench``);
- **trees**: a trunk cylinder from the ground into a crown ellipsoid whose horizontal
  semi-axes are the footprint's, crown bottom 1.6-2.6 m (class ``tree``, trunk included);
- **poles**: street lamps on the sidewalks, cylinders of radius 0.08 m and 6 m (class
  ``building``: the class list has no ``pole`` and its ids must not move).

Every solid lives in its own frame: centre ``(x, y, zc)``, turned by ``yaw`` about the
vertical, half extents ``(a, b, c)``. A box is ``|lx| <= a, |ly| <= b, |lz| <= c``; a
cylinder (vertical) ``lx^2 + ly^2 <= a^2, |lz| <= c``; an ellipsoid ``(lx/a)^2 + (ly/b)^2 +
(lz/c)^2 <= 1``. Rays are intersected analytically in float64 (slab test, quadratic), so
depth, masks and occlusion are exact to rounding.

The true surface of a world (for map evaluation) is the boundary of the union of the
ground half-space ``z <= 0`` and the solids: :func:`surface_distance` gives the distance of
any point to it and :func:`sample_surface` samples it on a grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from vloc_train.data.synth import classes as C

if TYPE_CHECKING:  # world.py imports this module; the type is only for annotations
    from vloc_train.data.synth.world import World, WorldObject

BOX, CYLINDER, ELLIPSOID = 0, 1, 2
KIND_NAMES = ("box", "cylinder", "ellipsoid")

# Materials pick the renderer's texture; faces looking straight up of the first four show
# the orthophoto (roof tiles, car decals, bench slats), the rest are procedural.
WALL, CAR_BODY, CAR_CABIN, BENCH_WOOD, TRUNK, CROWN, POLE_METAL = range(7)
MATERIAL_NAMES = ("wall", "car_body", "car_cabin", "bench", "trunk", "crown", "pole")
ORTHOPHOTO_TOPS = (WALL, CAR_BODY, CAR_CABIN, BENCH_WOOD)

BUILDING_HEIGHT_RANGE_M = (4.0, 15.0)
CAR_BODY_HEIGHT_M = 0.85
CAR_HEIGHT_RANGE_M = (1.45, 1.6)
BENCH_HEIGHT_M = 0.45
CROWN_BOTTOM_RANGE_M = (1.6, 2.6)
POLE_RADIUS_M = 0.08
POLE_HEIGHT_M = 6.0
POLE_SPACING_M = 12.0

# Grounded solids (all but crowns) are extended this far below the ground for the true
# surface: their bottom faces are buried, not surface.
_BURIED_M = 1000.0
_WALL_COLOURS_BGR = ((178, 196, 214), (150, 170, 190), (200, 205, 210), (120, 140, 170), (170, 180, 160),
                     (140, 150, 200), (210, 200, 185))


@dataclass(frozen=True)
class Structures:
    """The solids of a world as parallel arrays (one row per solid).

    ``group`` numbers the things (a car's two boxes, a tree's trunk and crown share one);
    ``object_index`` is the :class:`WorldObject` index in ``World.static_objects`` (cars,
    benches, trees) or -1 (buildings, poles).
    """

    kind: np.ndarray  # (S,) int: BOX, CYLINDER, ELLIPSOID
    class_id: np.ndarray  # (S,) uint8
    material: np.ndarray  # (S,) int
    centre: np.ndarray  # (S, 3) float64
    half: np.ndarray  # (S, 3) float64: a, b, c
    yaw_deg: np.ndarray  # (S,) float64
    colour: np.ndarray  # (S, 3) float32, BGR
    group: np.ndarray  # (S,) int
    object_index: np.ndarray  # (S,) int
    grounded: np.ndarray  # (S,) bool

    def __len__(self) -> int:
        return int(self.kind.size)

    @property
    def top(self) -> np.ndarray:
        return self.centre[:, 2] + self.half[:, 2]

    @property
    def bottom(self) -> np.ndarray:
        return self.centre[:, 2] - self.half[:, 2]

    @property
    def footprint_radius(self) -> np.ndarray:
        """Radius of a vertical cylinder about the centre that holds the whole solid."""
        return np.where(self.kind == BOX, np.hypot(self.half[:, 0], self.half[:, 1]),
                        np.maximum(self.half[:, 0], self.half[:, 1]))

    def corners(self) -> np.ndarray:
        """(S, 8, 3) world corners of each solid's bounding box (the solid itself for boxes)."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
        local = signs[None, :, :] * self.half[:, None, :]
        yaw = np.radians(self.yaw_deg)[:, None]
        cos, sin = np.cos(yaw), np.sin(yaw)
        x = local[..., 0] * cos - local[..., 1] * sin + self.centre[:, None, 0]
        y = local[..., 0] * sin + local[..., 1] * cos + self.centre[:, None, 1]
        return np.stack([x, y, local[..., 2] + self.centre[:, None, 2]], axis=-1)

    def describe(self, index: int) -> str:
        x, y, z = self.centre[index]
        return (f"{C.CLASS_NAMES[int(self.class_id[index])]} {KIND_NAMES[int(self.kind[index])]} #{index} "
                f"at ({x:.2f}, {y:.2f}), z {self.bottom[index]:.2f}..{self.top[index]:.2f} m")


# ----- building the solids --------------------------------------------------------------------

def build_structures(rng: np.random.Generator, buildings: list[tuple[float, float, float, float]],
                     static_objects: list[WorldObject], poles: list[tuple[float, float]]) -> Structures:
    """The solids of a world from its building rectangles, static objects and pole positions."""
    rows: list[tuple] = []  # kind, class, material, centre, half, yaw, colour, group, object index, grounded
    group = 0
    for (x0, y0, x1, y1) in buildings:
        height = float(rng.uniform(*BUILDING_HEIGHT_RANGE_M))
        colour = _WALL_COLOURS_BGR[int(rng.integers(len(_WALL_COLOURS_BGR)))]
        rows.append((BOX, C.BUILDING, WALL, ((x0 + x1) / 2, (y0 + y1) / 2, height / 2),
                     ((x1 - x0) / 2, (y1 - y0) / 2, height / 2), 0.0, colour, group, -1, True))
        group += 1
    for obj in static_objects:
        yaw = math.radians(obj.yaw_deg)
        half_l, half_w = obj.length_m / 2, obj.width_m / 2
        if obj.class_id == C.CAR:
            top = float(rng.uniform(*CAR_HEIGHT_RANGE_M))
            rows.append((BOX, C.CAR, CAR_BODY, (obj.x, obj.y, CAR_BODY_HEIGHT_M / 2),
                         (half_l, half_w, CAR_BODY_HEIGHT_M / 2), obj.yaw_deg, obj.colour, group, obj.index, True))
            # The cabin spans the decal's windscreen to rear window: local u in [-0.53, 0.47].
            shift = -0.03 * half_l
            cabin_c = (top - CAR_BODY_HEIGHT_M) / 2
            rows.append((BOX, C.CAR, CAR_CABIN, (obj.x + shift * math.cos(yaw), obj.y + shift * math.sin(yaw),
                                                 CAR_BODY_HEIGHT_M + cabin_c),
                         (0.5 * half_l, 0.82 * half_w, cabin_c), obj.yaw_deg, obj.colour, group, obj.index, True))
        elif obj.class_id == C.BENCH:
            rows.append((BOX, C.BENCH, BENCH_WOOD, (obj.x, obj.y, BENCH_HEIGHT_M / 2),
                         (half_l, half_w, BENCH_HEIGHT_M / 2), obj.yaw_deg, (40, 75, 115), group, obj.index, True))
        elif obj.class_id == C.TREE:
            crown_c = 0.5 * (half_l + half_w) * float(rng.uniform(0.8, 1.15))
            crown_z = float(rng.uniform(*CROWN_BOTTOM_RANGE_M)) + crown_c
            tint = rng.uniform(0.8, 1.2, 3)
            leaves = tuple(float(v) for v in np.array([35.0, 95.0, 40.0]) * tint)
            trunk_r = float(np.clip(0.1 * 0.5 * (half_l + half_w) + 0.05, 0.1, 0.3))
            rows.append((CYLINDER, C.TREE, TRUNK, (obj.x, obj.y, crown_z / 2), (trunk_r, trunk_r, crown_z / 2), 0.0,
                         (45, 65, 90), group, obj.index, True))
            rows.append((ELLIPSOID, C.TREE, CROWN, (obj.x, obj.y, crown_z), (half_l, half_w, crown_c), obj.yaw_deg,
                         leaves, group, obj.index, False))
        else:
            continue
        group += 1
    for (x, y) in poles:
        rows.append((CYLINDER, C.BUILDING, POLE_METAL, (x, y, POLE_HEIGHT_M / 2),
                     (POLE_RADIUS_M, POLE_RADIUS_M, POLE_HEIGHT_M / 2), 0.0, (112, 110, 108), group, -1, True))
        group += 1
    if not rows:
        return _empty()
    columns = list(zip(*rows))
    return Structures(
        kind=np.array(columns[0], np.int64), class_id=np.array(columns[1], np.uint8),
        material=np.array(columns[2], np.int64), centre=np.array(columns[3], np.float64),
        half=np.array(columns[4], np.float64), yaw_deg=np.array(columns[5], np.float64),
        colour=np.array(columns[6], np.float32), group=np.array(columns[7], np.int64),
        object_index=np.array(columns[8], np.int64), grounded=np.array(columns[9], bool))


def _empty() -> Structures:
    return Structures(np.zeros(0, np.int64), np.zeros(0, np.uint8), np.zeros(0, np.int64), np.zeros((0, 3)),
                      np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3), np.float32), np.zeros(0, np.int64),
                      np.zeros(0, np.int64), np.zeros(0, bool))


def structures_of(world: World) -> Structures:
    """The world's solids; refuses a world built without them."""
    solids = getattr(world, "structures", None)
    if solids is None:
        raise ValueError("this world is flat: build it with WorldConfig(structures=True) for 3-D solids")
    return solids


# ----- ray intersection -----------------------------------------------------------------------

def intersect(solids: Structures, index: int, origin: np.ndarray, directions: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Entry ray parameter (inf = miss) and world normal of rays ``origin + t d`` with solid ``index``.

    ``origin`` is one point (3,) or one per ray (..., 3), ``directions`` (..., 3) float64; t is
    in units of the direction vectors (the optical-axis depth for the renderer's (x, y, 1)
    rays). Origins inside the solid do not hit it.
    """
    yaw = math.radians(float(solids.yaw_deg[index]))
    cos, sin = math.cos(yaw), math.sin(yaw)
    rel = np.asarray(origin, np.float64) - solids.centre[index]
    o = (rel[..., 0] * cos + rel[..., 1] * sin, -rel[..., 0] * sin + rel[..., 1] * cos, rel[..., 2])
    dx = directions[..., 0] * cos + directions[..., 1] * sin
    dy = -directions[..., 0] * sin + directions[..., 1] * cos
    dz = directions[..., 2]
    a, b, c = solids.half[index]
    kind = int(solids.kind[index])
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if kind == BOX:
            t, nx, ny, nz = _box(o, dx, dy, dz, a, b, c)
        elif kind == CYLINDER:
            t, nx, ny, nz = _cylinder(o, dx, dy, dz, a, c)
        else:
            t, nx, ny, nz = _ellipsoid(o, dx, dy, dz, a, b, c)
    normal = np.stack([nx * cos - ny * sin, nx * sin + ny * cos, nz], axis=-1)
    return t, normal


def _slab(o: float, d: np.ndarray, half: float) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameters where the ray enters and leaves |coordinate| <= half (parallel rays: all or none)."""
    safe = np.where(d == 0.0, 1.0, d)
    t1, t2 = (-half - o) / safe, (half - o) / safe
    near, far = np.minimum(t1, t2), np.maximum(t1, t2)
    parallel = d == 0.0
    if np.any(parallel):
        inside = np.abs(o) <= half
        near = np.where(parallel, np.where(inside, -np.inf, np.inf), near)
        far = np.where(parallel, np.where(inside, np.inf, -np.inf), far)
    return near, far


def _box(o, dx, dy, dz, a, b, c):
    nx0, fx0 = _slab(o[0], dx, a)
    ny0, fy0 = _slab(o[1], dy, b)
    nz0, fz0 = _slab(o[2], dz, c)
    near = np.maximum(np.maximum(nx0, ny0), nz0)
    far = np.minimum(np.minimum(fx0, fy0), fz0)
    hit = (near <= far) & (near > 0.0)
    t = np.where(hit, near, np.inf)
    on_x = (near == nx0) & (nx0 >= ny0) & (nx0 >= nz0)
    on_y = ~on_x & (near == ny0) & (ny0 >= nz0)
    on_z = ~on_x & ~on_y
    return t, np.where(on_x, -np.sign(dx), 0.0), np.where(on_y, -np.sign(dy), 0.0), np.where(on_z, -np.sign(dz), 0.0)


def _cylinder(o, dx, dy, dz, radius, c):
    quad_a = dx * dx + dy * dy
    quad_b = 2.0 * (o[0] * dx + o[1] * dy)
    quad_c = o[0] * o[0] + o[1] * o[1] - radius * radius
    disc = quad_b * quad_b - 4.0 * quad_a * quad_c
    root = np.sqrt(np.maximum(disc, 0.0))
    # Numerically stable roots; vertical rays (quad_a = 0) are inside or outside for all t.
    q = -0.5 * (quad_b + np.where(quad_b >= 0, root, -root))
    vertical = quad_a < 1e-300
    r1 = np.where(vertical, 0.0, q / np.where(vertical, 1.0, quad_a))
    r2 = np.where(q == 0.0, r1, quad_c / np.where(q == 0.0, 1.0, q))
    side_near = np.where(disc >= 0, np.minimum(r1, r2), np.inf)
    side_far = np.where(disc >= 0, np.maximum(r1, r2), -np.inf)
    side_near = np.where(vertical, np.where(quad_c <= 0, -np.inf, np.inf), side_near)
    side_far = np.where(vertical, np.where(quad_c <= 0, np.inf, -np.inf), side_far)
    cap_near, cap_far = _slab(o[2], dz, c)
    near = np.maximum(side_near, cap_near)
    far = np.minimum(side_far, cap_far)
    hit = (near <= far) & (near > 0.0)
    t = np.where(hit, near, np.inf)
    on_side = side_near >= cap_near
    px = o[0] + np.where(hit, t, 0.0) * dx
    py = o[1] + np.where(hit, t, 0.0) * dy
    return (t, np.where(on_side, px / radius, 0.0), np.where(on_side, py / radius, 0.0),
            np.where(on_side, 0.0, -np.sign(dz)))


def _ellipsoid(o, dx, dy, dz, a, b, c):
    ox, oy, oz = o[0] / a, o[1] / b, o[2] / c
    sx, sy, sz = dx / a, dy / b, dz / c
    quad_a = sx * sx + sy * sy + sz * sz
    quad_b = 2.0 * (ox * sx + oy * sy + oz * sz)
    quad_c = ox * ox + oy * oy + oz * oz - 1.0
    disc = quad_b * quad_b - 4.0 * quad_a * quad_c
    root = np.sqrt(np.maximum(disc, 0.0))
    q = -0.5 * (quad_b + np.where(quad_b >= 0, root, -root))
    r1 = q / quad_a
    r2 = np.where(q == 0.0, r1, quad_c / np.where(q == 0.0, 1.0, q))
    near = np.minimum(r1, r2)
    hit = (disc >= 0) & (near > 0.0) & (quad_c > 0.0)
    t = np.where(hit, near, np.inf)
    tt = np.where(hit, t, 0.0)
    nx, ny, nz = (o[0] + tt * dx) / (a * a), (o[1] + tt * dy) / (b * b), (o[2] + tt * dz) / (c * c)
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    norm = np.where(norm > 0, norm, 1.0)
    return t, nx / norm, ny / norm, nz / norm


def shadowed(solids: Structures, points: np.ndarray, sun: np.ndarray, offset_m: float = 1e-4,
             cell_m: float = 2.0) -> np.ndarray:
    """Which surface points (N, 3) a solid hides from the sun (unit vector towards it, sun[2] > 0).

    Each point's ray towards the sun starts ``offset_m`` up the sun direction (off its own
    surface) and is intersected with every solid it can reach: those whose bounding box,
    swept down the sun direction to the lowest point, covers the point's ``cell_m`` grid
    cell (points are bucketed once, so each solid only touches the cells it can shade).
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    result = np.zeros(len(points), bool)
    if len(points) == 0 or len(solids) == 0:
        return result
    sun = np.asarray(sun, np.float64)
    origins = points + offset_m * sun
    corners = solids.corners()
    lowest = float(origins[:, 2].min())
    # Where the sun ray of a point at height `lowest` can meet each corner: shifted back along the sun.
    shift = np.maximum(corners[..., 2] - lowest, 0.0)[..., None] / sun[2] * sun[:2]
    swept = np.concatenate([corners[..., :2], corners[..., :2] - shift], axis=1)
    # Only points inside the region some solid can shade need a cell (far ground may reach the horizon).
    x0, y0 = swept[..., 0].min(), swept[..., 1].min()
    x1, y1 = swept[..., 0].max(), swept[..., 1].max()
    reachable = np.flatnonzero((origins[:, 0] >= x0) & (origins[:, 0] <= x1) & (origins[:, 1] >= y0)
                               & (origins[:, 1] <= y1))
    if reachable.size == 0:
        return result
    columns = np.floor((origins[reachable, 0] - x0) / cell_m).astype(np.int64)
    rows = np.floor((origins[reachable, 1] - y0) / cell_m).astype(np.int64)
    n_rows = int(rows.max()) + 1
    n_columns = int(columns.max()) + 1
    key = columns * n_rows + rows
    by_cell = np.argsort(key, kind="stable")
    order = reachable[by_cell]
    bounds = np.searchsorted(key[by_cell], np.arange(n_columns * n_rows + 1))
    tops = solids.top
    for index in range(len(solids)):
        c_lo = max(int(np.floor((swept[index, :, 0].min() - x0) / cell_m)), 0)
        c_hi = min(int(np.floor((swept[index, :, 0].max() - x0) / cell_m)), n_columns - 1)
        r_lo = max(int(np.floor((swept[index, :, 1].min() - y0) / cell_m)), 0)
        r_hi = min(int(np.floor((swept[index, :, 1].max() - y0) / cell_m)), n_rows - 1)
        if c_hi < c_lo or r_hi < r_lo:
            continue
        pieces = [order[bounds[c * n_rows + r_lo]:bounds[c * n_rows + r_hi + 1]] for c in range(c_lo, c_hi + 1)]
        chosen = np.concatenate(pieces)
        chosen = chosen[(origins[chosen, 2] < tops[index]) & ~result[chosen]]
        if chosen.size == 0:
            continue
        t, _ = intersect(solids, index, origins[chosen], np.broadcast_to(sun, (chosen.size, 3)))
        result[chosen[np.isfinite(t)]] = True
    return result


# ----- inside tests, clearance and the true surface ------------------------------------------------

def signed_distances(solids: Structures, index: int, points: np.ndarray, buried: bool = True) -> np.ndarray:
    """Exact signed distance (negative inside) of ``points`` (N, 3) to solid ``index``.

    ``buried``: grounded solids extend far below the ground, so their bottom faces (which
    touch the ground and are no surface) never count as the nearest face.
    """
    yaw = math.radians(float(solids.yaw_deg[index]))
    cos, sin = math.cos(yaw), math.sin(yaw)
    rel = np.asarray(points, np.float64) - solids.centre[index]
    lx = rel[:, 0] * cos + rel[:, 1] * sin
    ly = -rel[:, 0] * sin + rel[:, 1] * cos
    lz = rel[:, 2]
    a, b, c = solids.half[index]
    if buried and solids.grounded[index]:
        # Keep the top, move the bottom to -_BURIED_M: a new half height and centre offset.
        top = c
        c = (top + _BURIED_M + solids.centre[index, 2]) / 2
        lz = lz - (top - c)
    kind = int(solids.kind[index])
    if kind == BOX:
        qx, qy, qz = np.abs(lx) - a, np.abs(ly) - b, np.abs(lz) - c
        outside = np.sqrt(np.maximum(qx, 0) ** 2 + np.maximum(qy, 0) ** 2 + np.maximum(qz, 0) ** 2)
        return outside + np.minimum(np.maximum(np.maximum(qx, qy), qz), 0.0)
    if kind == CYLINDER:
        qr, qz = np.hypot(lx, ly) - a, np.abs(lz) - c
        return np.minimum(np.maximum(qr, qz), 0.0) + np.hypot(np.maximum(qr, 0), np.maximum(qz, 0))
    return _ellipsoid_signed_distance(np.column_stack([lx, ly, lz]), np.array([a, b, c]))


def _ellipsoid_signed_distance(local: np.ndarray, axes: np.ndarray, iterations: int = 100) -> np.ndarray:
    """Signed distance to an axis-aligned ellipsoid by bisection on the Lagrange parameter (Eberly).

    The closest point is x_i = e_i^2 y_i / (t + e_i^2) with sum (e_i y_i / (t + e_i^2))^2 = 1,
    a root on (-e_min^2, inf) where the sum decreases monotonically. Exact for points outside;
    inside, exact unless the point lies on a plane through the shortest axis (measure zero).
    """
    y = np.abs(local)
    e2 = axes * axes
    inside = np.sum((y / axes) ** 2, axis=1) < 1.0
    e_min = float(axes.min())
    minor = int(np.argmin(axes))
    low = -e_min * e_min + e_min * y[:, minor]
    high = -e_min * e_min + np.sqrt(np.sum((axes * y) ** 2, axis=1))
    low = np.minimum(low, high)
    for _ in range(iterations):
        mid = 0.5 * (low + high)
        value = np.sum((axes * y / np.maximum(mid[:, None] + e2, 1e-300)) ** 2, axis=1) - 1.0
        low = np.where(value > 0, mid, low)
        high = np.where(value > 0, high, mid)
    t = 0.5 * (low + high)
    closest = e2 * y / np.maximum(t[:, None] + e2, 1e-300)
    distance = np.linalg.norm(y - closest, axis=1)
    return np.where(inside, -distance, distance)


def _candidates(solids: Structures, points: np.ndarray, reach: np.ndarray | float) -> list[tuple[int, np.ndarray]]:
    """Per solid, the indices of points within its footprint radius plus ``reach`` horizontally."""
    order = np.argsort(points[:, 0], kind="stable")
    xs = points[order, 0]
    reach_max = float(np.max(reach)) if np.size(reach) else 0.0
    out = []
    radius = solids.footprint_radius
    for index in range(len(solids)):
        cx, cy = solids.centre[index, :2]
        span = radius[index] + reach_max
        lo, hi = np.searchsorted(xs, [cx - span, cx + span], side="left")
        if hi <= lo:
            continue
        chosen = order[lo:hi]
        near = np.abs(points[chosen, 1] - cy) <= span
        if np.ndim(reach):
            horizontal = np.hypot(points[chosen, 0] - cx, points[chosen, 1] - cy)
            near &= horizontal <= radius[index] + np.asarray(reach)[chosen]
        if near.any():
            out.append((index, chosen[near]))
    return out


def signed_surface_distance(world: World, points_xyz: np.ndarray) -> np.ndarray:
    """Signed distance (negative below ground or inside a solid) of points (N, 3) to the true surface.

    The surface is the boundary of the union of the ground half-space z <= 0 and the
    solids, its value the minimum of the parts' exact signed distances: exact for every
    point outside the union (above ground and outside all solids); inside, the depth below
    the nearest face of the part the point is in.
    """
    points = np.asarray(points_xyz, np.float64).reshape(-1, 3)
    best = points[:, 2].copy()
    solids = getattr(world, "structures", None)
    if solids is None or len(solids) == 0 or len(points) == 0:
        return best
    # A solid can only lower a point's value where its bounding cylinder lies within |best|
    # horizontally (inside points: only solids that contain them). First the solids within
    # a metre, which settles almost every point near a surface; then, for the points still
    # farther than that from everything, the solids within their current distance.
    near_m = 1.0
    for index, chosen in _candidates(solids, points, np.minimum(np.abs(best), near_m)):
        best[chosen] = np.minimum(best[chosen], signed_distances(solids, index, points[chosen]))
    far = np.flatnonzero(best > near_m)
    if far.size:
        for index, chosen in _candidates(solids, points[far], best[far]):
            rows = far[chosen]
            best[rows] = np.minimum(best[rows], signed_distances(solids, index, points[rows]))
    return best


def surface_distance(world: World, points_xyz: np.ndarray) -> np.ndarray:
    """Distance (metres, >= 0) of world points (N, 3) to the nearest true surface: ground or solid.

    A flat world's surface is the ground plane (distance |z|). See
    :func:`signed_surface_distance` for the sign and the exactness.
    """
    return np.abs(signed_surface_distance(world, points_xyz))


def inside_solid(world: World, points_xyz: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
    """Which points lie inside a solid or closer than ``margin_m`` to one (bottom faces not buried)."""
    points = np.asarray(points_xyz, np.float64).reshape(-1, 3)
    result = np.zeros(len(points), bool)
    solids = getattr(world, "structures", None)
    if solids is None or len(solids) == 0:
        return result
    for index, chosen in _candidates(solids, points, float(margin_m)):
        result[chosen] |= signed_distances(solids, index, points[chosen], buried=False) < margin_m
    return result


def clear_altitude(world: World, x: float, y: float, altitude_m: float, clearance_m: float,
                   lift_above_m: float | None = None) -> float:
    """A height for a camera at (x, y, ``altitude_m``) that keeps it ``clearance_m`` from every solid.

    Unchanged when the camera is already that clear; otherwise it goes straight up to
    ``lift_above_m`` (default ``clearance_m``, at least ``clearance_m``) above the highest
    solid that reaches within ``clearance_m`` of its vertical line.
    """
    lift = clearance_m if lift_above_m is None else max(float(lift_above_m), clearance_m)
    point = np.array([[x, y, altitude_m]], np.float64)
    if not inside_solid(world, point, clearance_m)[0]:
        return float(altitude_m)
    solids = structures_of(world)
    column = np.array([[x, y, 0.0]])
    tops = []
    for index in range(len(solids)):
        # Horizontal distance from the vertical line to the solid: its distance at the solid's mid-height.
        probe = column.copy()
        probe[0, 2] = solids.centre[index, 2]
        if signed_distances(solids, index, probe, buried=False)[0] < clearance_m:
            tops.append(float(solids.top[index]))
    return max(float(altitude_m), max(tops) + lift) if tops else float(altitude_m)


def sample_surface(world: World, bounds: tuple[float, float, float, float], spacing_m: float = 0.05
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Points on the true surface inside ``bounds`` (x0, y0, x1, y1) about ``spacing_m`` apart, and their classes.

    The ground is sampled on a grid (cell centres) except where a solid stands on it;
    every solid whose centre lies inside ``bounds`` is sampled over its whole surface,
    except the parts buried in another solid (a cabin's base, a trunk inside its crown)
    and the bottom faces on the ground. Classes are ground class-map ids for ground points
    (markers and dynamic objects are not part of the static surface) and solid classes.
    """
    if spacing_m <= 0:
        raise ValueError(f"spacing must be positive, got {spacing_m}")
    x0, y0, x1, y1 = (float(v) for v in bounds)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"bounds {bounds}: need x0 < x1 and y0 < y1")
    xs = np.arange(x0 + spacing_m / 2, x1, spacing_m)
    ys = np.arange(y0 + spacing_m / 2, y1, spacing_m)
    gx, gy = np.meshgrid(xs, ys)
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    ground_classes = np.array([world.class_at(x, y) for x, y in ground[:, :2]], np.uint8) if len(ground) < 2000 \
        else _ground_classes(world, ground)
    solids = getattr(world, "structures", None)
    if solids is None or len(solids) == 0:
        return ground, ground_classes
    covered = np.zeros(len(ground), bool)
    for index, chosen in _candidates(solids, ground, 0.0):
        # Buried: a ground point under a grounded solid lies on its bottom face, which is no surface.
        covered[chosen] |= signed_distances(solids, index, ground[chosen], buried=True) < -1e-9
    points, labels = [ground[~covered]], [ground_classes[~covered]]
    inside = (solids.centre[:, 0] >= x0) & (solids.centre[:, 0] < x1) & (solids.centre[:, 1] >= y0) \
        & (solids.centre[:, 1] < y1)
    for index in np.flatnonzero(inside):
        samples = _solid_samples(solids, int(index), spacing_m)
        keep = np.ones(len(samples), bool)
        for other, chosen in _candidates(solids, samples, 0.0):
            if other != index:
                keep[chosen] &= signed_distances(solids, other, samples[chosen], buried=True) >= -1e-9
        points.append(samples[keep])
        labels.append(np.full(int(keep.sum()), solids.class_id[index], np.uint8))
    return np.vstack(points), np.concatenate(labels)


def _ground_classes(world: World, points: np.ndarray) -> np.ndarray:
    col, row = world.to_px(points[:, 0], points[:, 1])
    last = world.size_px - 1
    return world.class_map[np.clip(np.round(row), 0, last).astype(int), np.clip(np.round(col), 0, last).astype(int)]


def _solid_samples(solids: Structures, index: int, spacing: float) -> np.ndarray:
    """Surface points of one solid about ``spacing`` apart (no bottom face for grounded solids), world frame."""
    a, b, c = solids.half[index]
    kind = int(solids.kind[index])
    if kind == BOX:
        u = np.arange(-a + spacing / 2, a, spacing) if 2 * a > spacing else np.zeros(1)
        v = np.arange(-b + spacing / 2, b, spacing) if 2 * b > spacing else np.zeros(1)
        w = np.arange(-c + spacing / 2, c, spacing) if 2 * c > spacing else np.zeros(1)
        faces = []
        uu, vv = np.meshgrid(u, v)
        faces.append(np.column_stack([uu.ravel(), vv.ravel(), np.full(uu.size, c)]))
        if not solids.grounded[index]:
            faces.append(np.column_stack([uu.ravel(), vv.ravel(), np.full(uu.size, -c)]))
        for sign in (-1.0, 1.0):
            uu, ww = np.meshgrid(u, w)
            faces.append(np.column_stack([uu.ravel(), np.full(uu.size, sign * b), ww.ravel()]))
            vv, ww = np.meshgrid(v, w)
            faces.append(np.column_stack([np.full(vv.size, sign * a), vv.ravel(), ww.ravel()]))
        local = np.vstack(faces)
    elif kind == CYLINDER:
        count = max(8, int(math.ceil(2 * math.pi * a / spacing)))
        angles = np.arange(count) * 2 * math.pi / count
        w = np.arange(-c + spacing / 2, c, spacing) if 2 * c > spacing else np.zeros(1)
        aa, ww = np.meshgrid(angles, w)
        side = np.column_stack([a * np.cos(aa.ravel()), a * np.sin(aa.ravel()), ww.ravel()])
        radii = np.arange(spacing / 2, a, spacing) if a > spacing / 2 else np.zeros(1)
        cap = [np.column_stack([r * np.cos(np.arange(n) * 2 * math.pi / n), r * np.sin(np.arange(n) * 2 * math.pi / n),
                                np.full(n, c)]) for r in radii for n in [max(1, int(math.ceil(2 * math.pi * r / spacing)))]]
        local = np.vstack([side] + cap)
    else:
        # A Fibonacci sphere, stretched: about area / spacing^2 points (Thomsen's area formula).
        p = 1.6075
        area = 4 * math.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p)
        local = fibonacci_ellipsoid(a, b, c, max(16, int(area / (spacing * spacing))))
    return solid_to_world(solids, index, local)


def fibonacci_ellipsoid(a: float, b: float, c: float, count: int) -> np.ndarray:
    """``count`` near-uniform points on the ellipsoid of semi-axes a, b, c (a stretched Fibonacci sphere)."""
    k = np.arange(count) + 0.5
    polar = np.arccos(1 - 2 * k / count)
    azimuth = math.pi * (1 + 5 ** 0.5) * k
    return np.column_stack([a * np.sin(polar) * np.cos(azimuth), b * np.sin(polar) * np.sin(azimuth), c * np.cos(polar)])


def solid_to_world(solids: Structures, index: int, local: np.ndarray) -> np.ndarray:
    """Points (N, 3) in solid ``index``'s frame (centred, yaw 0) -> world coordinates."""
    yaw = math.radians(float(solids.yaw_deg[index]))
    cos, sin = math.cos(yaw), math.sin(yaw)
    world_xy = np.column_stack([local[:, 0] * cos - local[:, 1] * sin, local[:, 0] * sin + local[:, 1] * cos])
    return np.column_stack([world_xy + solids.centre[index, :2], local[:, 2] + solids.centre[index, 2]])


__all__ = ["Structures", "build_structures", "structures_of", "intersect", "shadowed", "signed_distances",
           "signed_surface_distance", "surface_distance", "inside_solid", "clear_altitude", "sample_surface",
           "BOX", "CYLINDER", "ELLIPSOID", "MATERIAL_NAMES", "ORTHOPHOTO_TOPS"]
