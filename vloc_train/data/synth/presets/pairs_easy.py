"""``pairs_easy``: the place-recognition pairs of earlier versions (``pairs.EASY``), for the quickstart.

The same renderer and layout as ``pairs``; see ``pairs.py`` for both difficulties.
"""

from __future__ import annotations

from pathlib import Path

from vloc_train.data.synth.generate import Progress
from vloc_train.data.synth.io import BackgroundWriter
from vloc_train.data.synth.presets import pairs


def write_dataset(out: Path, seed: int, size: str, progress: Progress, writer: BackgroundWriter) -> None:
    pairs.write_dataset(out, seed, size, progress, writer, preset="pairs_easy")
