"""Pairs CSVs from the synthetic ``objects`` set's loop truth, for training a Siamese model on that world.

The objects set (``vloc-data generate objects``) visits every place several times under changed
viewpoint, movers and light, and ``loop_truth/<split>.csv`` lists every pair of frames whose
ground footprints overlap (IoU >= 0.1) with ``loop`` 1 at IoU >= 0.4. Here:

- **positives** are the loop-1 rows (each unordered pair once);
- **negatives** pair each positive's first frame with ``negatives_per_positive`` frames whose
  footprints do not overlap it at all (not listed in the truth), drawn with a seeded generator;
- pairs that overlap a little (0.1 <= IoU < 0.4) are in neither: they are neither the same place
  nor clearly another one.

Splits stay those of the set (places split 7:1:2 by the generator), so no place is in two CSVs.
Image paths are written relative to the output folder; the set's images are not copied.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import yaml
from vloc_runtime.formats import FormatError, atomic_write_text, read_csv_rows

from vloc_train.data.convert import ConversionSummary
from vloc_train.data.formats.pairs import write_pairs_csv

SPLITS = ("train", "val", "test")


def _read_visits(dataset: Path) -> dict[str, dict[str, str]]:
    """``<split>/<file name>`` -> its visits.csv row."""
    rows = read_csv_rows(dataset / "visits.csv", ("split", "image", "lighting"),
                         "visits file (expected an objects set from `vloc-data generate objects`)")
    return {f"{row['split']}/{Path(row['image']).name}": row for _, row in rows}


def _read_overlaps(path: Path, frames: set[str]) -> tuple[set[tuple[str, str]], set[tuple[str, str]]]:
    """(loop pairs, every listed pair), unordered (sorted names); every name must be a frame of the split."""
    loops, listed = set(), set()
    for number, row in read_csv_rows(path, ("image", "reference", "loop"), "loop truth file"):
        names = tuple(sorted((Path(row["image"]).name, Path(row["reference"]).name)))
        unknown = [n for n in names if n not in frames]
        if unknown:
            raise FormatError(path, f"{unknown[0]} is not a frame of this split in visits.csv", number)
        if row["loop"] not in ("0", "1"):
            raise FormatError(path, f"loop must be 0 or 1, got {row['loop']!r}", number)
        listed.add(names)
        if row["loop"] == "1":
            loops.add(names)
    return loops, listed


def object_loops_to_pairs(
    source: str | os.PathLike, out_dir: str | os.PathLike, negatives_per_positive: int = 1, seed: int = 0
) -> ConversionSummary:
    """Write ``out_dir/{train,val,test}.csv`` (``image_a,image_b,label,lighting_a,lighting_b``) and
    ``dataset.yaml``."""
    source, out_dir = Path(source), Path(out_dir)
    if negatives_per_positive < 1:
        raise ValueError(f"negatives_per_positive must be >= 1, got {negatives_per_positive}")
    visits = _read_visits(source)
    rng = np.random.default_rng(seed)
    written: dict[str, int] = {}
    summary = ConversionSummary(out_dir)
    for split in SPLITS:
        truth = source / "loop_truth" / f"{split}.csv"
        frames = sorted(key.split("/", 1)[1] for key in visits if key.startswith(f"{split}/"))
        if len(frames) < 2:
            raise FormatError(source / "visits.csv", f"{len(frames)} frame(s) in split {split!r}; need at least 2")
        for name in frames:
            if not (source / "images" / split / name).is_file():
                raise FormatError(source / "images" / split / name, "image listed in visits.csv not found")
        loops, listed = _read_overlaps(truth, set(frames))
        image_dir = os.path.relpath(source / "images" / split, out_dir)

        def row(first: str, second: str, label: int, split: str = split, image_dir: str = image_dir) -> dict:
            return {"image_a": f"{image_dir}/{first}", "image_b": f"{image_dir}/{second}", "label": label,
                    "lighting_a": visits[f"{split}/{first}"]["lighting"],
                    "lighting_b": visits[f"{split}/{second}"]["lighting"]}

        rows, drawn, short = [], set(), 0
        for first, second in sorted(loops):
            rows.append(row(first, second, 1))
            apart = [f for f in frames if f != first and tuple(sorted((first, f))) not in listed]
            if not apart:
                raise FormatError(truth, f"{first} overlaps every other frame of {split}: no negative to draw")
            unused = [f for f in apart if tuple(sorted((first, f))) not in drawn]  # each pair once per file
            short += max(negatives_per_positive - len(unused), 0)
            for index in sorted(rng.choice(len(unused), size=min(negatives_per_positive, len(unused)), replace=False)):
                drawn.add(tuple(sorted((first, unused[int(index)]))))
                rows.append(row(first, unused[int(index)], 0))
        if not loops:
            raise FormatError(truth, "no loop-1 row: nothing to train or score on")
        write_pairs_csv(out_dir / f"{split}.csv", rows, ["lighting_a", "lighting_b"])
        written[f"{split}.csv"] = len(rows)
        summary.add(f"{split} pairs", len(rows))
        summary.add(f"{split} partial overlaps left out", len(listed - loops))
        if short:
            summary.add(f"{split} negatives short (every non-overlapping pair already drawn)", short)
    parameters = {"source": str(source), "converter": "objects-pairs", "negatives_per_positive": negatives_per_positive,
                  "seed": seed, "files": written}
    atomic_write_text(out_dir / "dataset.yaml", yaml.safe_dump(parameters, sort_keys=False))
    return summary
