"""A contact sheet for ``flight`` datasets (``vloc-data show`` covers the other presets).

The world's orthophoto with every trajectory drawn on it (learning pass green,
localization pass red), beside sample frames of each pass.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml
from vloc_runtime.formats import read_tum
from vloc_runtime.subcommands import CommandError

from vloc_train.data.synth.io import write_png
from vloc_train.data.synth.world import WorldConfig, build_world


def flight_contact_sheet(dataset: str | Path, out: str | Path, frames_per_pass: int = 4, tile: int = 200) -> Path:
    dataset, out = Path(dataset), Path(out)
    spec_path = dataset / "dataset.yaml"
    if not spec_path.is_file():
        raise CommandError(f"{dataset}: no dataset.yaml; expected a folder made by vloc-data generate flight")
    spec = yaml.safe_load(spec_path.read_text())
    world_spec = spec["world"]
    world = build_world(WorldConfig(seed=int(world_spec["seed"]), extent_m=float(world_spec["extent_m"]),
                                    resolution_m=float(world_spec["resolution_m"])))
    rows = len(spec["trajectories"]) * 2
    map_size = tile * rows // 2 * 2
    scale = map_size / world.extent_m
    world_map = cv2.resize(world.orthophoto, (map_size, map_size), interpolation=cv2.INTER_AREA)
    strips = []
    for name in spec["trajectories"]:
        for pass_name, colour in (("learning", (60, 220, 60)), ("localization", (40, 40, 230))):
            folder = dataset / name / pass_name
            trajectory = read_tum(folder / "poses.txt")
            points = np.column_stack([trajectory.positions[:, 0] * scale,
                                      (world.extent_m - trajectory.positions[:, 1]) * scale])
            cv2.polylines(world_map, [np.round(points * 16).astype(np.int32)], False, colour, 2, cv2.LINE_AA, 4)
            images = sorted((folder / "images").glob("*.png"))
            picks = np.linspace(0, len(images) - 1, frames_per_pass).round().astype(int)
            tiles = []
            for index in picks:
                frame = cv2.imread(str(images[index]))
                frame = cv2.resize(frame, (tile, tile * frame.shape[0] // frame.shape[1]))
                cv2.putText(frame, f"{name}/{pass_name} #{index}", (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                            (255, 255, 255), 1, cv2.LINE_AA)
                tiles.append(frame)
            strips.append(np.hstack(tiles))
        start = points[0] if len(points) else (0, 0)
        cv2.putText(world_map, name, (int(start[0]) + 6, int(start[1]) - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                    (255, 255, 255), 2, cv2.LINE_AA)
    frames = np.vstack(strips)
    height = max(frames.shape[0], world_map.shape[0])
    canvas = np.full((height, world_map.shape[1] + frames.shape[1] + 8, 3), 255, np.uint8)
    canvas[: world_map.shape[0], : world_map.shape[1]] = world_map
    canvas[: frames.shape[0], world_map.shape[1] + 8:] = frames
    write_png(out, canvas)
    return out
