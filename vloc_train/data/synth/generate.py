"""``generate(preset, out, seed, size)``: render one of the five dataset presets into a folder.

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
from vloc_runtime.subcommands import CommandError

from vloc_train.data.synth.io import BackgroundWriter

PRESETS: dict[str, str] = {
    "pairs": "place-recognition pairs CSV at 224x224 (seed 000): positives, hard and easy negatives",
    "markers": "UAVLD-like marker detection + keypoints (seed 002): YOLO pose, VOC, camera, markers.csv, poses",
    "segmentation": "semantic masks, depth, object boxes and poses (seed 003)",
    "flight": "loop / figure-8 / S-shape flights (seed 000): learning and localization passes with TUM poses",
    "objects": "static and dynamic object boxes across revisits of the same places (seed 001)",
}
SIZES = ("small", "paper")
GENERATOR_VERSION = 1


class Progress:
    """Progress reporting hook: the CLI passes a rich bar; the default does nothing."""

    def start(self, total: int, description: str) -> None:  # noqa: B027 - optional hook
        pass

    def advance(self, steps: int = 1) -> None:  # noqa: B027 - optional hook
        pass


def generator_stamp(preset: str, seed: int, size: str) -> dict[str, object]:
    return {"preset": preset, "seed": int(seed), "size": size, "version": GENERATOR_VERSION}


def generate(preset: str, out: str | os.PathLike, seed: int = 0, size: str = "small", *,
             overwrite: bool = False, progress: Progress | None = None) -> Path:
    """Render ``preset`` ('pairs', 'markers', 'segmentation', 'flight', 'objects') into ``out``; returns ``out``."""
    if preset not in PRESETS:
        raise CommandError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    if size not in SIZES:
        raise CommandError(f"unknown size {size!r}; choose from {', '.join(SIZES)}")
    if int(seed) < 0:
        raise CommandError(f"seed must be a non-negative integer, got {seed}")
    out = Path(out).expanduser().resolve()
    stamp = generator_stamp(preset, seed, size)
    if out.exists():
        if not out.is_dir():
            raise CommandError(f"{out}: exists and is not a folder")
        if _existing_stamp(out) == stamp and not overwrite:
            return out
        if any(out.iterdir()) and not overwrite:
            raise CommandError(f"{out}: folder is not empty and holds no {preset}/seed {seed}/{size} dataset; "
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
            write_dataset(staging, int(seed), size, progress or Progress(), writer)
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
