"""`vloc-data convert objects-pairs`: pairs CSVs from an objects set's loop truth."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from vloc_runtime.formats import FormatError

from vloc_train.cli.data import main as data_main
from vloc_train.data.formats.pairs import read_pairs_csv
from vloc_train.data.object_pairs import object_loops_to_pairs
from vloc_train.data.places import places_from_pairs

# split -> places; each place visited 3 times (v00 map, v01 same light, v02 changed light)
PLACES = {"train": ["p000", "p001", "p002", "p003"], "val": ["p004", "p005"], "test": ["p006", "p007"]}


def _objects_set(root: Path, extra_truth: dict[str, list[tuple[str, str, float]]] | None = None) -> Path:
    visits, lighting = [], {"00": "map", "01": "same", "02": "changed"}
    for split, places in PLACES.items():
        (root / "images" / split).mkdir(parents=True)
        truth = []
        for place in places:
            names = [f"v{visit}_{place}.png" for visit in ("00", "01", "02")]
            for name in names:
                Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(root / "images" / split / name)
                visits.append({"image": f"images/{split}/{name}", "split": split, "lighting": lighting[name[1:3]]})
            # the map and the same-light revisit overlap fully, the changed-light visit only with the map
            truth += [(names[1], names[0], 0.9, 1), (names[2], names[0], 0.6, 1), (names[2], names[1], 0.3, 0)]
        truth += [(a, b, iou, int(iou >= 0.4)) for a, b, iou in (extra_truth or {}).get(split, [])]
        (root / "loop_truth").mkdir(exist_ok=True)
        with (root / "loop_truth" / f"{split}.csv").open("w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["image", "reference", "footprint_iou", "loop"])
            writer.writerows(truth)
    with (root / "visits.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, ["image", "split", "lighting"])
        writer.writeheader()
        writer.writerows(visits)
    return root


def test_loop_rows_are_positives_and_negatives_never_overlap(tmp_path: Path) -> None:
    # p000's map frame also overlaps p001's map frame a little: never drawn as a negative of it
    source = _objects_set(tmp_path / "objects", {"train": [("v00_p001.png", "v00_p000.png", 0.2)]})
    summary = object_loops_to_pairs(source, tmp_path / "pairs", negatives_per_positive=2, seed=3)
    assert summary.counts["train pairs"] == 4 * 2 * 3 and summary.counts["train partial overlaps left out"] == 5
    for split, places in PLACES.items():
        records = read_pairs_csv(tmp_path / "pairs" / f"{split}.csv")
        positives = {tuple(sorted((r.image_a.name, r.image_b.name))) for r in records if r.label == 1}
        assert positives == {pair for p in places for pair in (("v00_" + p + ".png", "v01_" + p + ".png"),
                                                                ("v00_" + p + ".png", "v02_" + p + ".png"))}
        assert len({frozenset((r.image_a, r.image_b)) for r in records}) == len(records)  # no pair twice
        for record in records:
            assert record.image_a.is_file() and record.image_a.parent == (source / "images" / split).resolve()
            if record.label == 0:
                assert record.image_a.name[4:] != record.image_b.name[4:]  # another place
                assert {record.image_a.name, record.image_b.name} != {"v00_p000.png", "v00_p001.png"}
        # one place per place of the set, its three visits joined through the map frame
        assert sorted(len(p) for p in places_from_pairs(records)) == [3] * len(places)
    with (tmp_path / "pairs" / "test.csv").open(newline="") as handle:
        row = next(csv.DictReader(handle))
    assert (row["lighting_a"], row["lighting_b"]) == ("map", "same")
    again = object_loops_to_pairs(source, tmp_path / "again", negatives_per_positive=2, seed=3)
    assert again.counts == summary.counts
    assert (tmp_path / "again" / "train.csv").read_text() == (tmp_path / "pairs" / "train.csv").read_text()


def test_bad_sets_are_refused_with_the_file(tmp_path: Path) -> None:
    source = _objects_set(tmp_path / "objects", {"val": [("v00_p999.png", "v00_p004.png", 0.5)]})
    with pytest.raises(FormatError, match=r"val\.csv.*v00_p999\.png is not a frame"):
        object_loops_to_pairs(source, tmp_path / "pairs")
    (source / "visits.csv").unlink()
    with pytest.raises(FormatError, match="visits.csv"):
        object_loops_to_pairs(source, tmp_path / "pairs")


def test_a_split_of_one_place_has_no_negative(tmp_path: Path) -> None:
    source = _objects_set(tmp_path / "objects")
    lines = (source / "visits.csv").read_text().splitlines()
    (source / "visits.csv").write_text("\n".join(line for line in lines if "p005" not in line) + "\n")
    truth = (source / "loop_truth" / "val.csv").read_text().splitlines()
    (source / "loop_truth" / "val.csv").write_text("\n".join(line for line in truth if "p005" not in line) + "\n")
    with pytest.raises(FormatError, match="overlaps every other frame of val"):
        object_loops_to_pairs(source, tmp_path / "pairs")


def test_cli_converts_and_validates(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = _objects_set(tmp_path / "objects")
    assert data_main(["convert", "objects-pairs", str(source), "--out", str(tmp_path / "pairs")]) == 0
    out = capsys.readouterr().out
    assert "16 train pairs" in out
    assert sorted(p.name for p in (tmp_path / "pairs").glob("[!.]*")) == ["dataset.yaml", "test.csv", "train.csv", "val.csv"]
