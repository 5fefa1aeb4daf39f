"""The semantic classes of the synthetic world: ids, names and display colours.

Class ids are the pixel values of the segmentation masks. ``sky`` (0) is what a ray
that misses the ground sees; 255 is reserved as the ignore index and never rendered.
"""

from __future__ import annotations

SKY, ROAD, GRASS, BUILDING, WATER, TREE, PAVEMENT, CAR, PERSON, BENCH, ANIMAL, MARKER = range(12)

CLASS_NAMES: tuple[str, ...] = (
    "sky",
    "road",
    "grass",
    "building",
    "water",
    "tree",
    "pavement",
    "car",
    "person",
    "bench",
    "animal",
    "marker",
)

IGNORE_INDEX = 255

# RGB display colours for masks (contact sheets, overlays); not the rendered textures.
PALETTE: tuple[tuple[int, int, int], ...] = (
    (135, 206, 235),
    (70, 70, 70),
    (60, 160, 60),
    (180, 60, 50),
    (40, 90, 200),
    (20, 100, 20),
    (200, 200, 190),
    (250, 170, 30),
    (220, 20, 60),
    (150, 100, 50),
    (160, 80, 200),
    (255, 255, 0),
)

# Objects that stay put between visits (object-level loop closure keeps these) and
# those that move or vanish (it must ignore them).
STATIC_OBJECT_CLASSES: tuple[int, ...] = (CAR, BENCH, TREE)
DYNAMIC_OBJECT_CLASSES: tuple[int, ...] = (PERSON, ANIMAL)
OBJECT_CLASSES: tuple[int, ...] = (CAR, PERSON, BENCH, ANIMAL, TREE)
