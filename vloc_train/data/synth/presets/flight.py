"""``flight``: image sequences along the seed-000 scenes, for VO, loop closure and mapping.

Each trajectory is flown twice: a ``learning`` pass (frames every 0.125 m, the LSR of seed
000, at noon) and a later ``localization`` pass (every 0.5 m, the CSR, at another time of
day, slightly off the learning path, with people and animals moved). Speed 0.5 m/s, so
timestamps are distance / 0.5. Nadir camera at 5 m by default.

Layout: ``<trajectory>/<pass>/images/*.png`` + ``<trajectory>/<pass>/poses.txt`` (TUM
camera-to-world; timestamps in seconds) + ``<trajectory>/<pass>/meta.csv``, ``camera.yaml``,
``dataset.yaml``. Trajectories: ``loop`` (24 m), ``figure8`` (42.5 m), ``s_shape`` (22 m),
and with ``--size paper`` also ``survey`` (a lawn-mower flight).

Each pass also has ``depth/*.png`` (uint16 millimetres along the optical axis, 0 = invalid:
sky or beyond 65.535 m; ``DEPTH_SCALE`` = 1000 per metre) and ``masks/*.png`` (uint8 class
ids, ``classes.CLASS_NAMES``), same size and stem as the image, for the semantic map and
its evaluation. They are truth: rendered before the pass's lighting and noise.

Options (off by default; then images, poses, meta and dataset.yaml are byte-identical to
earlier versions): ``structures=True`` (``--structures``) renders the 3-D solids; each
trajectory then flies at one altitude, the default 5 m or, where a solid comes closer than
``CLEARANCE_M`` to any frame of either pass, the lowest altitude clear of all of them
(``structures.clear_altitude``; recorded per trajectory in dataset.yaml).
``tilt_deg`` (``--tilt``) tilts the camera forward along the heading (90 = nadir).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from vloc_runtime.formats import write_tum
from vloc_runtime.progress import Progress

from vloc_train.data.synth import classes as C
from vloc_train.data.synth.camera import default_camera
from vloc_train.data.synth.conditions import Condition, apply_condition
from vloc_train.data.synth.io import BackgroundWriter, write_csv, write_yaml
from vloc_train.data.synth.presets._common import (
    camera_record,
    header,
    preset_world,
    structures_record,
    with_structures,
    world_record,
    write_camera,
)
from vloc_train.data.synth.render import render
from vloc_train.data.synth.structures import clear_altitude
from vloc_train.data.synth.trajectories import (
    DEFAULT_SPEED_M_S,
    LEARNING_SPACING_M,
    LOCALIZATION_SPACING_M,
    SCENE_LENGTHS_M,
    PathSamples,
    scene,
    survey,
)

SETTINGS = {"small": {"width": 320, "height": 240, "survey": False}, "paper": {"width": 640, "height": 480, "survey": True}}
ALTITUDE_M = 5.0
LATERAL_OFFSET_M = 0.15
# Where each scene sits, as fractions of the world extent.
ANCHORS = {"loop": (0.30, 0.62), "figure8": (0.62, 0.62), "s_shape": (0.45, 0.18)}
PASSES = {"learning": (LEARNING_SPACING_M, "noon", 0), "localization": (LOCALIZATION_SPACING_M, "evening", 1)}
DEPTH_SCALE = 1000
CLEARANCE_M = 1.0


def _pass_condition(time_of_day: str, frame_seed: int) -> Condition:
    from vloc_train.data.synth.conditions import TIMES_OF_DAY

    gain, gamma, kelvin = TIMES_OF_DAY[time_of_day]
    return Condition(time_of_day=time_of_day, brightness=gain, gamma=gamma, temperature_k=kelvin, noise_sigma=2.0,
                     noise_seed=frame_seed)


def write_dataset(out: Path, seed: int, size: str, progress: Progress, writer: BackgroundWriter,
                  structures: bool = False, tilt_deg: float = 90.0) -> None:
    settings = SETTINGS[size]
    world = with_structures(preset_world(seed)) if structures else preset_world(seed)
    camera = default_camera(settings["width"], settings["height"])
    rng = np.random.default_rng(np.random.SeedSequence([seed, 4000]))
    extent = world.extent_m
    paths: dict[str, dict[str, PathSamples]] = {}
    for name, (fx, fy) in ANCHORS.items():
        anchor = (fx * extent, fy * extent)
        paths[name] = {p: scene(name, anchor, spacing, start_m=0.0 if p == "learning" else spacing / 2)
                       for p, (spacing, _, _) in PASSES.items()}
    if settings["survey"]:
        bounds = (10.0, 10.0, extent - 10.0, extent - 10.0)
        survey_rng = np.random.default_rng(np.random.SeedSequence([seed, 4001]))
        learning = survey(survey_rng, bounds, spacing_m=PASSES["learning"][0], max_length_m=160.0)
        localization_rng = np.random.default_rng(np.random.SeedSequence([seed, 4001]))  # the same flight plan
        localization = survey(localization_rng, bounds, spacing_m=PASSES["localization"][0], max_length_m=160.0)
        paths["survey"] = {"learning": learning, "localization": localization}
    total = sum(len(p.distances_m) for passes in paths.values() for p in passes.values())
    progress.start(total, f"flight ({size})")
    record: dict[str, dict] = {}
    lifted = 0
    for name, passes in paths.items():
        record[name] = {"length_m": SCENE_LENGTHS_M.get(name, round(float(passes["learning"].distances_m[-1]), 3)),
                        "closed_loop": name in ("loop", "figure8")}
        altitude = ALTITUDE_M
        if structures:
            altitude = _clear_flight_altitude(world, passes)
            record[name]["altitude_m"] = round(altitude, 4)
            lifted += altitude != ALTITUDE_M
        for pass_name, samples in passes.items():
            spacing, time_of_day, visit = PASSES[pass_name]
            offsets = None
            if pass_name == "localization":
                phase = rng.uniform(0, 2 * np.pi)
                offsets = LATERAL_OFFSET_M * np.sin(samples.distances_m / 3.0 + phase)
            trajectory = samples.trajectory(altitude, tilt_deg, DEFAULT_SPEED_M_S, offsets)
            folder = out / name / pass_name
            meta = []
            for index, pose in enumerate(trajectory.matrices()):
                frame_seed = int(rng.integers(0, 2**31 - 1))
                condition = _pass_condition(time_of_day, frame_seed)
                view = render(world, camera, pose, visit=visit)
                image_name = f"{index:06d}.png"
                writer.png(folder / "images" / image_name, apply_condition(view.image, condition))
                writer.png(folder / "masks" / image_name, view.classes)
                writer.depth_png(folder / "depth" / image_name, view.depth, DEPTH_SCALE)
                meta.append([image_name, f"{trajectory.timestamps[index]:.4f}", f"{samples.distances_m[index]:.4f}",
                             time_of_day, visit, frame_seed])
                progress.advance()
            write_tum(folder / "poses.txt", trajectory)
            write_csv(folder / "meta.csv", ["image", "timestamp_s", "distance_m", "time_of_day", "visit", "noise_seed"],
                      meta)
            record[name][pass_name] = {"frames": len(trajectory), "spacing_m": spacing, "time_of_day": time_of_day,
                                       "visit": visit, "poses": f"{name}/{pass_name}/poses.txt"}
    write_camera(out, camera)
    options: dict[str, object] = {}
    if structures:
        options["structures"] = True
    if tilt_deg != 90.0:
        options["tilt_deg"] = float(tilt_deg)
    # Keys new with the options go only into datasets that use them: default datasets stay byte-identical.
    extra: dict[str, object] = {}
    if options:
        extra = {"depth": "<trajectory>/<pass>/depth", "masks": "<trajectory>/<pass>/masks", "depth_scale": DEPTH_SCALE,
                 "depth_meaning": "uint16 = metres along the optical axis x depth_scale; 0 = invalid (sky, > 65.535 m)",
                 "names": list(C.CLASS_NAMES)}
    if structures:
        rule = ("each trajectory flies at one altitude: altitude_m, or the lowest one keeping every frame of both "
                "passes camera_clearance_m (+ the localization weave) from every solid (trajectories.<name>.altitude_m)")
        extra["structures"] = structures_record(world, CLEARANCE_M, rule, {"lifted_trajectories": lifted})
    write_yaml(out / "dataset.yaml", {
        **header("flight", seed, size, options or None),
        "task": "flight",
        "trajectories": record,
        "passes": ["learning", "localization"],
        "speed_m_s": DEFAULT_SPEED_M_S,
        "altitude_m": ALTITUDE_M,
        "tilt_deg": float(tilt_deg),
        "learning_spacing_m": LEARNING_SPACING_M,
        "localization_spacing_m": LOCALIZATION_SPACING_M,
        "localization_lateral_offset_m": LATERAL_OFFSET_M,
        "timestamps": "seconds = distance along the path / speed",
        "world": world_record(world),
        "camera": camera_record(camera),
        **extra,
    }, header="vloc synthetic dataset: flights with learning and localization passes (vloc-data generate flight)")


def _clear_flight_altitude(world, passes: dict[str, PathSamples]) -> float:
    """The lowest altitude >= ALTITUDE_M keeping every frame of every pass CLEARANCE_M from every solid.

    Checked on the unshifted path with the clearance widened by the localization pass's
    largest lateral offset, so the result does not depend on (or draw from) its random phase.
    """
    altitude = ALTITUDE_M
    for samples in passes.values():
        for x, y in samples.positions:
            altitude = max(altitude, clear_altitude(world, float(x), float(y), ALTITUDE_M,
                                                    CLEARANCE_M + LATERAL_OFFSET_M))
    return float(altitude)
