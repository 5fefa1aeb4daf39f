"""``generate(preset, out, seed, size)``: render one of the dataset presets (``PRESETS``) into a folder.

Options that change what is rendered (``structures``: 3-D solids for the segmentation and
flight presets; ``tilt_deg``: the flight camera's tilt) are off by default, and only a
request that sets one records it in the generator stamp, so default datasets stay
byte-identical to those of earlier versions.

The dataset is written into a hidden temporary folder beside ``out`` and renamed into
place at the end, so ``out`` is either absent, the previous dataset, or complete.
Calling again with the same preset, seed and size returns the existing folder at once;
anything else in ``out`` is refused unless ``overwrite=True``.
"""

from __future__ import annotations

import importlib
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import yaml
from vloc_runtime.progress import Progress
from vloc_runtime.subcommands import CommandError

from vloc_train.data.synth.io import BackgroundWriter

PRESETS: dict[str, str] = {
    "pairs": "place-recognition pairs at 224x224 (seed 000), hard: seasons, weather, shadows, viewpoint and "
             "altitude change, partial overlap, neighbouring places on the same visit as negatives",
    "pairs_easy": "the pairs of earlier versions (seed 000): small viewpoint change, another time of day",
    "markers": "UAVLD-like marker detection + keypoints (seed 002): YOLO pose, VOC, camera, markers.csv, poses",
    "segmentation": "semantic masks, depth, object boxes and poses (seed 003)",
    "flight": "loop / figure-8 / S-shape flights (seed 000): learning and localization passes with TUM poses",
    "objects": "static and dynamic object boxes across revisits of the same places (seed 001)",
}
SIZES = ("small", "paper")
GENERATOR_VERSION = 1
# Presets whose output changed since: their stamp carries this version, so a folder of the
# earlier version is not taken for the new one (``pairs`` 2: the hard world; its earlier
# version lives on as ``pairs_easy``).
PRESET_VERSIONS: dict[str, int] = {"pairs": 2}
STRUCTURE_PRESETS = ("segmentation", "flight")
TILT_PRESETS = ("flight",)
TILT_RANGE_DEG = (10.0, 90.0)


def generator_stamp(preset: str, seed: int, size: str, options: dict[str, object] | None = None) -> dict[str, object]:
    """What identifies a dataset; ``options`` (non-default render options) only when there are any."""
    stamp: dict[str, object] = {"preset": preset, "seed": int(seed), "size": size, "version": PRESET_VERSIONS.get(preset, GENERATOR_VERSION)}
    if options:
        stamp["options"] = dict(options)
    return stamp


def preset_options(preset: str, structures: bool = False, tilt_deg: float | None = None) -> dict[str, object]:
    """The non-default options of a request, checked against the preset (refused where they do not apply)."""
    options: dict[str, object] = {}
    if structures:
        if preset not in STRUCTURE_PRESETS:
            raise CommandError(f"--structures applies to the {' and '.join(STRUCTURE_PRESETS)} presets, not {preset!r}")
        options["structures"] = True
    if tilt_deg is not None:
        if preset not in TILT_PRESETS:
            raise CommandError(f"--tilt applies to the {', '.join(TILT_PRESETS)} preset only, not {preset!r}")
        low, high = TILT_RANGE_DEG
        if not low <= float(tilt_deg) <= high:
            raise CommandError(f"--tilt must lie in [{low:g}, {high:g}] degrees (90 = nadir), got {tilt_deg}")
        if float(tilt_deg) != 90.0:
            options["tilt_deg"] = float(tilt_deg)
    return options


def generate(preset: str, out: str | os.PathLike, seed: int = 0, size: str = "small", *,
             overwrite: bool = False, progress: Progress | None = None, structures: bool = False,
             tilt_deg: float | None = None) -> Path:
    """Render ``preset`` ('pairs', 'pairs_easy', 'markers', 'segmentation', 'flight', 'objects') into ``out``; returns ``out``.

    ``structures=True`` (segmentation, flight) renders the world's 3-D solids; ``tilt_deg``
    (flight) tilts the flight camera (90 = nadir, the default).
    """
    if preset not in PRESETS:
        raise CommandError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    if size not in SIZES:
        raise CommandError(f"unknown size {size!r}; choose from {', '.join(SIZES)}")
    if int(seed) < 0:
        raise CommandError(f"seed must be a non-negative integer, got {seed}")
    options = preset_options(preset, structures, tilt_deg)
    out = Path(out).expanduser().resolve()
    stamp = generator_stamp(preset, seed, size, options)
    if out.exists():
        if not out.is_dir():
            raise CommandError(f"{out}: exists and is not a folder")
        if _existing_stamp(out) == stamp and not overwrite:
            return out
        if any(out.iterdir()) and not overwrite:
            wanted = f"{preset}/seed {seed}/{size}" + "".join(f"/{key}={value}" for key, value in options.items())
            raise CommandError(f"{out}: folder is not empty and holds no {wanted} dataset; "
                               "choose another --out or pass --overwrite")
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(staging, 0o777 & ~umask)  # mkdtemp's 0700 would make the dataset private
    module = importlib.import_module(f"vloc_train.data.synth.presets.{preset}")
    write_dataset: Callable[..., None] = module.write_dataset
    try:
        # One background PNG writer per dataset; leaving the block waits for every pending file.
        with BackgroundWriter() as writer:
            # Options go by keyword and only when set: presets without options keep their signature.
            write_dataset(staging, int(seed), size, progress or Progress(enabled=False), writer, **options)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    try:
        if out.exists() and (overwrite or not any(out.iterdir())):
            retired = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, retired)
            os.replace(staging, out)
            shutil.rmtree(retired, ignore_errors=True)
        else:
            os.replace(staging, out)
    except OSError:
        # Another process (e.g. another DDP rank) finished the same dataset first: keep theirs.
        shutil.rmtree(staging, ignore_errors=True)
        if _existing_stamp(out) != stamp:
            raise
    return out


def _existing_stamp(out: Path) -> dict[str, object] | None:
    path = out / "dataset.yaml"
    if not path.is_file():
        return None
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, OSError, UnicodeDecodeError):
        return None
    return data.get("generator") if isinstance(data, dict) else None
