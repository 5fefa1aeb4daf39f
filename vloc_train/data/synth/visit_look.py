"""What a visit does to the look of the ground: season, weather, snow cover and the sun's shadows.

The world is painted once (``world.py``); a :class:`VisitLook` changes how a render of it
looks on one visit, before the camera's own condition (time-of-day exposure, blur, noise,
JPEG: ``conditions.py``) is applied. Everything is a function of the look (and its
``seed``), so a view can be re-created from the recorded fields.

- **Season** (``SEASONS``): per-class recolouring that keeps each pixel's texture (the
  class's colour is pulled towards a season colour, scaled by the pixel's own brightness):
  spring lightens grass and trees, autumn turns grass straw-coloured and tree crowns orange,
  red and yellow in world-anchored patches, winter makes grass dull brown-grey, crowns bare
  grey-brown and ponds icy.
- **Snow cover** (``snow_cover`` in [0, 1]): world-anchored patches (fractal noise on a
  0.1 m world grid, new each visit) cover each class in proportion to how well snow stays
  on it (grass, roofs and pavement most, roads less, water never), so the same place looks
  different from one snowy visit to the next.
- **Sun and shadows**: the flat world's buildings, trees and cars have nominal heights
  (``SHADOW_HEIGHTS_M``); their footprints cast shadows away from the sun
  (``sun_azimuth_deg``, direction *towards* the sun, degrees counter-clockwise from east;
  ``sun_elevation_deg``), of length height / tan(elevation), darkening what lies in them by
  ``shadow_strength`` (0 under an overcast sky). Computed on the world grid, so shadow
  direction and length change with the time of day exactly as a footprint would.
- **Weather** (``WEATHERS``): clear; haze (a uniform veil); fog (a veil growing with depth
  along each ray, in drifting banks); rain (darker, wet roads and pavement, a light veil and
  slanted streaks); snow (falling flakes, over a snow cover).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import cv2
import numpy as np

from vloc_train.data.synth import classes as C
from vloc_train.data.synth.noise import fractal_noise
from vloc_train.data.synth.render import Render
from vloc_train.data.synth.world import World

SEASONS = ("summer", "spring", "autumn", "winter")
WEATHERS = ("clear", "haze", "fog", "rain", "snow")
GRID_M = 0.1  # world grid of the per-visit fields (shadows, snow patches, leaf colours)
# Nominal heights of the flat world's painted objects, for their shadows.
SHADOW_HEIGHTS_M: dict[int, float] = {C.BUILDING: 7.0, C.TREE: 5.0, C.CAR: 1.5}
MAX_SHADOW_M = 14.0  # a low sun's shadows are cut here (they are faint by then anyway)
# How well snow stays on each class (1 = everywhere the patch reaches).
SNOW_RECEPTIVITY: dict[int, float] = {C.GRASS: 1.0, C.BUILDING: 1.0, C.PAVEMENT: 0.85, C.CAR: 0.8, C.BENCH: 0.8,
                                      C.TREE: 0.6, C.ROAD: 0.35, C.MARKER: 0.25}
SNOW_BGR = np.array([238.0, 236.0, 232.0], np.float32)
# Season colours (BGR) and how far each class's colour is pulled towards them.
SEASON_COLOURS: dict[str, dict[int, tuple[tuple[float, float, float], float]]] = {
    "summer": {},
    "spring": {C.GRASS: ((70.0, 200.0, 140.0), 0.4), C.TREE: ((100.0, 210.0, 150.0), 0.45)},
    "autumn": {C.GRASS: ((70.0, 150.0, 170.0), 0.55)},  # crowns: the leaf palette below
    "winter": {C.GRASS: ((100.0, 112.0, 118.0), 0.65), C.TREE: ((85.0, 95.0, 105.0), 0.75),
               C.WATER: ((205.0, 195.0, 185.0), 0.6)},
}
AUTUMN_LEAVES_BGR = np.array([[30.0, 110.0, 215.0], [40.0, 50.0, 175.0], [40.0, 175.0, 215.0], [45.0, 130.0, 150.0]],
                             np.float32)
AUTUMN_LEAF_AMOUNT = 0.75


@dataclass(frozen=True)
class VisitLook:
    """Everything a visit changes about the ground's look (geometry stays)."""

    season: str = "summer"
    weather: str = "clear"
    weather_amount: float = 0.0  # 0..1: how thick the haze/fog, how hard the rain or snowfall
    snow_cover: float = 0.0
    sun_azimuth_deg: float = 270.0
    sun_elevation_deg: float = 55.0
    shadow_strength: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.season not in SEASONS:
            raise ValueError(f"unknown season {self.season!r}; expected one of {', '.join(SEASONS)}")
        if self.weather not in WEATHERS:
            raise ValueError(f"unknown weather {self.weather!r}; expected one of {', '.join(WEATHERS)}")
        for name in ("weather_amount", "snow_cover", "shadow_strength"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if not 0.0 < self.sun_elevation_deg <= 90.0:
            raise ValueError(f"sun_elevation_deg must lie in (0, 90], got {self.sun_elevation_deg}")

    def as_record(self) -> dict[str, str]:
        return {f"look_{key}": (f"{value:.4g}" if isinstance(value, float) else str(value))
                for key, value in asdict(self).items()}

    @staticmethod
    def record_fields() -> list[str]:
        return [f"look_{f.name}" for f in fields(VisitLook)]

    def short(self) -> str:
        """``season/weather`` (the pairs CSV's look columns)."""
        return f"{self.season}/{self.weather}"


# Sun per time of day (conditions.TIMES_OF_DAY): azimuth centre and spread, elevation range, shadow strength.
SUN_BY_TIME: dict[str, tuple[float, float, tuple[float, float], float]] = {
    "morning": (20.0, 25.0, (15.0, 30.0), 0.55),
    "noon": (270.0, 35.0, (45.0, 65.0), 0.6),
    "overcast": (270.0, 60.0, (30.0, 60.0), 0.0),
    "evening": (160.0, 25.0, (12.0, 25.0), 0.5),
    "dusk": (180.0, 20.0, (6.0, 12.0), 0.25),
}


def random_visit_look(rng: np.random.Generator, time_of_day: str, weather_probability: float = 0.6,
                      seasons: tuple[str, ...] = SEASONS, shadows: bool = True) -> VisitLook:
    """A seeded look for a visit at ``time_of_day``: season, weather (with ``weather_probability``), sun."""
    if time_of_day not in SUN_BY_TIME:
        raise ValueError(f"unknown time of day {time_of_day!r}; expected one of {', '.join(SUN_BY_TIME)}")
    season = str(rng.choice(list(seasons)))
    if rng.random() < weather_probability:
        choices = ("haze", "fog", "snow") if season == "winter" else ("haze", "fog", "rain")
        weather = str(rng.choice(list(choices)))
    else:
        weather = "clear"
    amount = float(rng.uniform(0.4, 1.0)) if weather != "clear" else 0.0
    snow_cover = 0.0
    if season == "winter" and (weather == "snow" or rng.random() < 0.5):
        snow_cover = float(rng.uniform(0.35, 0.95))
    centre, spread, (low, high), strength = SUN_BY_TIME[time_of_day]
    azimuth = float((centre + rng.uniform(-spread, spread)) % 360.0)
    elevation = float(rng.uniform(low, high))
    if weather in ("fog", "rain", "snow") or not shadows:
        strength = 0.0
    elif weather == "haze":
        strength *= 0.6
    return VisitLook(season, weather, amount, snow_cover, azimuth, elevation, float(strength),
                     int(rng.integers(0, 2**31 - 1)))


def apply_visit_look(world: World, view: Render, look: VisitLook) -> np.ndarray:
    """``view.image`` as the ground looks on a visit with ``look`` (uint8 BGR; the render is not changed)."""
    image = view.image.astype(np.float32)
    rng = np.random.default_rng(look.seed)
    ground = view.hit
    _apply_season(world, view, look, image, rng)
    if look.snow_cover > 0:
        _apply_snow_cover(world, view, look, image, rng)
    if look.shadow_strength > 0 and ground.any():
        shade = _sample_grid(world, shadow_field(world, look.sun_azimuth_deg, look.sun_elevation_deg), view)
        image *= (1.0 - look.shadow_strength * np.where(ground, shade, 0.0))[..., None]
    if look.weather != "clear":
        image = _apply_weather(view, look, image, rng)
    return np.clip(image, 0, 255).round().astype(np.uint8)


# ------------------------------------------------------------------------------ world grids
def _grid_size(world: World) -> int:
    return int(round(world.extent_m / GRID_M))


def _sample_grid(world: World, grid: np.ndarray, view: Render) -> np.ndarray:
    """A world-grid field at each pixel's ground point (bilinear; 0 where the pixel misses the ground)."""
    col = (view.ground_x / GRID_M - 0.5).astype(np.float32)
    row = ((world.extent_m - view.ground_y) / GRID_M - 0.5).astype(np.float32)
    col = np.where(view.hit, col, -10.0).astype(np.float32)
    row = np.where(view.hit, row, -10.0).astype(np.float32)
    return cv2.remap(grid, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


_OCCLUDER_CACHE: dict[object, dict[int, np.ndarray]] = {}


def occluder_masks(world: World) -> dict[int, np.ndarray]:
    """Share of each world-grid cell covered by each shadow-casting class (float32, cached per world)."""
    key = world.config
    if key not in _OCCLUDER_CACHE:
        n = _grid_size(world)
        _OCCLUDER_CACHE.clear()  # one world at a time is all a preset uses
        _OCCLUDER_CACHE[key] = {cls: cv2.resize((world.class_map == cls).astype(np.float32), (n, n),
                                                interpolation=cv2.INTER_AREA) for cls in SHADOW_HEIGHTS_M}
    return _OCCLUDER_CACHE[key]


def directional_smear(mask: np.ndarray, direction_colrow: tuple[float, float], length_px: float) -> np.ndarray:
    """max over t in [0, length_px] of ``mask`` shifted by t * direction (one pixel per unit).

    Doubling: after each step the result covers every shift in [0, covered]; the last step
    shifts by the remainder, so the reach is exactly ``length_px``.
    """
    out = mask.copy()
    covered = 0.0
    dc, dr = direction_colrow
    h, w = mask.shape
    while covered < length_px:
        step = min(covered + 1.0, length_px - covered) if covered > 0 else min(1.0, length_px)
        shift = np.float32([[1, 0, step * dc], [0, 1, step * dr]])
        moved = cv2.warpAffine(out, shift, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        np.maximum(out, moved, out=out)
        covered += step
    return out


def shadow_field(world: World, sun_azimuth_deg: float, sun_elevation_deg: float) -> np.ndarray:
    """World-grid share of each cell in the shadow of a building, tree or car (float32 in [0, 1]).

    A class's own footprint is not shadowed by itself (roofs and crowns stay lit); shadows of
    taller classes fall on lower ones.
    """
    masks = occluder_masks(world)
    towards = math.radians(sun_azimuth_deg)
    # Away from the sun; grid columns run east, rows run south.
    direction = (-math.cos(towards), math.sin(towards))
    per_metre = 1.0 / math.tan(math.radians(sun_elevation_deg))
    field = np.zeros_like(next(iter(masks.values())))
    taller = np.zeros_like(field)
    for cls, height in sorted(SHADOW_HEIGHTS_M.items(), key=lambda item: -item[1]):
        length = min(height * per_metre, MAX_SHADOW_M) / GRID_M
        shade = directional_smear(masks[cls], direction, length) if length >= 0.5 else masks[cls]
        taller = np.maximum(taller, masks[cls])
        np.maximum(field, shade * (1.0 - taller), out=field)
    return field


def _visit_noise(world: World, rng: np.random.Generator, largest_m: float) -> np.ndarray:
    n = _grid_size(world)
    noise = fractal_noise(rng, n, n, largest_px=largest_m / GRID_M, smallest_px=2.0, persistence=0.55)
    spread = float(noise.std())
    return noise / (spread if spread > 1e-9 else 1.0)


def _uniform(z: np.ndarray) -> np.ndarray:
    """Standard-normal scores to about-uniform [0, 1] (the normal CDF, tanh form)."""
    return 0.5 * (1.0 + np.tanh(0.7978845608 * (z + 0.044715 * z * z * z)))


# ------------------------------------------------------------------------------ steps
def _grey(image: np.ndarray) -> np.ndarray:
    return image[..., 0] * 0.114 + image[..., 1] * 0.587 + image[..., 2] * 0.299


def _pull(image: np.ndarray, where: np.ndarray, target_bgr: np.ndarray, amount: float | np.ndarray) -> None:
    """Pull ``where`` pixels' colour towards ``target_bgr`` (per pixel or one colour), keeping their texture."""
    if not where.any():
        return
    grey = _grey(image[where])
    relative = grey / max(float(grey.mean()), 1.0)
    target = np.asarray(target_bgr, np.float32).reshape(-1, 3) * relative[:, None]
    weight = np.asarray(amount, np.float32).reshape(-1, 1) if np.ndim(amount) else np.float32(amount)
    image[where] = image[where] * (1.0 - weight) + target * weight


def _apply_season(world: World, view: Render, look: VisitLook, image: np.ndarray, rng: np.random.Generator) -> None:
    for cls, (colour, amount) in SEASON_COLOURS[look.season].items():
        _pull(image, view.classes == cls, np.array(colour, np.float32), amount)
    if look.season == "autumn":
        crowns = view.classes == C.TREE
        if crowns.any():
            patch = _uniform(_sample_grid(world, _visit_noise(world, rng, 3.0), view)[crowns])
            index = np.minimum((patch * len(AUTUMN_LEAVES_BGR)).astype(int), len(AUTUMN_LEAVES_BGR) - 1)
            _pull(image, crowns, AUTUMN_LEAVES_BGR[index], AUTUMN_LEAF_AMOUNT)


def _apply_snow_cover(world: World, view: Render, look: VisitLook, image: np.ndarray, rng: np.random.Generator) -> None:
    receptivity = np.zeros(256, np.float32)
    for cls, value in SNOW_RECEPTIVITY.items():
        receptivity[cls] = value
    reach = look.snow_cover * receptivity[view.classes]
    patch = _uniform(_sample_grid(world, _visit_noise(world, rng, 4.0), view))
    # A soft edge (0.08 of the patch scale) so the border of a patch is not one pixel sharp.
    cover = np.clip((reach - patch) / 0.08 + 0.5, 0.0, 1.0) * view.hit
    texture = (_grey(image) / 128.0)[..., None]
    snow = SNOW_BGR * (0.88 + 0.12 * texture)
    image[:] = image * (1.0 - cover[..., None]) + snow * cover[..., None]


def _apply_weather(view: Render, look: VisitLook, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = image.shape[:2]
    amount = look.weather_amount
    if look.weather == "haze":
        veil = np.array([205.0, 200.0, 190.0], np.float32)
        share = 0.15 + 0.3 * amount
        return image * (1.0 - share) + veil * share
    if look.weather == "fog":
        veil = np.array([200.0, 200.0, 196.0], np.float32)
        visibility = 60.0 - 45.0 * amount  # metres
        depth = np.where(view.depth > 0, view.depth, 200.0)
        banks = fractal_noise(rng, h, w, largest_px=max(8.0, w / 2.0), smallest_px=4.0) * 0.35 + 1.0
        share = np.clip((1.0 - np.exp(-depth / visibility)) * banks, 0.0, 0.9)[..., None]
        return image * (1.0 - share) + veil * share
    if look.weather == "rain":
        wet = np.isin(view.classes, (C.ROAD, C.PAVEMENT))
        image[wet] *= 0.72
        image = image * 0.82 + np.array([150.0, 145.0, 140.0], np.float32) * (0.1 + 0.1 * amount)
        return _streaks(image, rng, slant=float(rng.uniform(-0.3, 0.3)), count=int(w * h / 1500 * (0.5 + amount)),
                        length=(8.0, 22.0), thickness=1, alpha=0.35)
    # Snowfall: round flakes, a few larger and blurred (nearer the camera).
    return _streaks(image, rng, slant=float(rng.uniform(-0.5, 0.5)), count=int(w * h / 400 * (0.4 + amount)),
                    length=(0.0, 2.0), thickness=2, alpha=0.8)


def _streaks(image: np.ndarray, rng: np.random.Generator, slant: float, count: int, length: tuple[float, float],
             thickness: int, alpha: float) -> np.ndarray:
    h, w = image.shape[:2]
    layer = np.zeros((h, w), np.uint8)
    xs, ys = rng.uniform(0, w, count), rng.uniform(0, h, count)
    lengths = rng.uniform(*length, count)
    for x, y, size in zip(xs, ys, lengths):
        cv2.line(layer, (int(x), int(y)), (int(x + slant * size), int(y + size)), 255, thickness, cv2.LINE_AA)
    share = (cv2.GaussianBlur(layer, (0, 0), 0.6).astype(np.float32) / 255.0 * alpha)[..., None]
    return image * (1.0 - share) + 225.0 * share
