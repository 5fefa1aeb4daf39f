"""The table scripts pool the seeds of a row: mean ± std and n, the paper beside, notes on overlapping spreads.

Run folders are fabricated (metrics.json files as vloc-train writes them); the expected means and
standard deviations come from numpy, independently of the module's statistics.
"""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import numpy as np
import pytest

from vloc_train.run import tables
from vloc_train.run.spine import CONFIG_DIR

SCRIPTS = CONFIG_DIR.parent / "scripts"


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


def write_run(folder: Path, experiment: str, seed: int | None, stamp: float, config: str = "cfgA", **metrics: float) -> Path:
    folder.mkdir(parents=True)
    record = {"experiment": experiment, "config_hash_without_seed": config, "params": 3_000_000, "gflops": 2.1, "epochs": 24, **metrics}
    if seed is not None:
        record["seed"] = seed
    path = folder / "metrics.json"
    path.write_text(json.dumps(record))
    os.utime(path, (stamp, stamp))
    return path


def test_rows_pool_every_seed_with_numpy_mean_and_sample_std(tmp_path: Path) -> None:
    values = {1: 0.548, 2: 0.518, 3: 0.530}
    for index, (seed, value) in enumerate(values.items()):
        write_run(tmp_path / "sweep" / str(index), "yolov8n_cpu", seed, 1_000 + index, **{"test/map50": value})
    rows = tables.gather_runs([tmp_path], [("yolov8n", "YOLOv8n")])
    row = rows["yolov8n"]
    assert row.n == 3 and row.seeds == [1, 2, 3]
    summary = row.spread("test/map50")
    assert summary is not None
    assert summary.mean == pytest.approx(np.mean(list(values.values())), abs=1e-12)
    assert summary.std == pytest.approx(np.std(list(values.values()), ddof=1), abs=1e-12)
    assert summary.text(3) == f"{np.mean(list(values.values())):.3f} ± {np.std(list(values.values()), ddof=1):.3f}"


def test_a_repeated_seed_counts_once_and_another_config_is_left_out(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_run(tmp_path / "a" / "0", "lightv8n_cpu", 1, 1_000, **{"test/map50": 0.40})
    write_run(tmp_path / "b" / "0", "lightv8n_cpu", 1, 2_000, **{"test/map50": 0.44})  # seed 1 again, newer: counts
    write_run(tmp_path / "b" / "1", "lightv8n_cpu", 2, 2_000, **{"test/map50": 0.46})
    write_run(tmp_path / "c" / "0", "lightv8n_cpu", 3, 500, config="cfgOther", **{"test/map50": 0.99})  # other epochs
    row = tables.gather_runs([tmp_path], [("lightv8n", "Lightv8n")], "t")["lightv8n"]
    assert row.seeds == [1, 2]
    assert row.spread("test/map50").mean == pytest.approx(0.45)
    warning = capsys.readouterr().err
    assert "seed 1 again" in warning and "another config" in warning and str(tmp_path / "c" / "0") in warning


def test_debug_runs_are_never_rows(tmp_path: Path) -> None:
    write_run(tmp_path / "0", "yolov8n_cpu_debug_fdr", 1, 1_000, **{"test/map50": 0.0})
    # The debug run still carries the experiment's tags (YOLOv8n): it must not match by tag either.
    path = tmp_path / "0" / "metrics.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "tags": ["YOLOv8n"]}))
    assert tables.gather_runs([tmp_path], [("yolov8n", "YOLOv8n")]) == {}


def test_a_run_of_another_paper_never_joins_a_row_by_its_model_tag(tmp_path: Path) -> None:
    # objects_yolov8n_cpu (seed 001's object loops) carries the tag YOLOv8n; Table 6 (seed 002) must not take it.
    write_run(tmp_path / "objects", "objects_yolov8n_cpu", 100, 1_000, **{"test/map50": 0.39})
    path = tmp_path / "objects" / "metrics.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "tags": ["seed001", "objects", "YOLOv8n", "cpu"]}))
    write_run(tmp_path / "renamed", "my_yolov8n_variant", 1, 1_000, **{"test/map50": 0.55})
    renamed = tmp_path / "renamed" / "metrics.json"
    renamed.write_text(json.dumps({**json.loads(renamed.read_text()), "tags": ["seed002", "table6", "YOLOv8n"]}))
    rows = tables.gather_runs([tmp_path], [("yolov8n", "YOLOv8n")], paper_tag="seed002")
    assert rows["yolov8n"].files == [str(renamed)]
    # Without a paper to check against, the tag alone still names the row (both runs join it).
    assert tables.gather_runs([tmp_path], [("yolov8n", "YOLOv8n")])["yolov8n"].n == 2


def test_spread_notes_name_differences_within_the_spread(tmp_path: Path) -> None:
    # A: 0.50 ± 0.02, B: 0.51 ± 0.02 (overlap), C: 0.70 ± 0.01 (apart from both), D: one seed.
    for row, seeds in {"a": [0.48, 0.50, 0.52], "b": [0.49, 0.51, 0.53], "c": [0.69, 0.70, 0.71], "d": [0.60]}.items():
        for seed, value in enumerate(seeds):
            write_run(tmp_path / row / str(seed), row, seed, 1_000 + seed, **{"test/miou": value})
    rows = [("a", "A"), ("b", "B"), ("c", "C"), ("d", "D")]
    summaries = tables.seed_summaries([tmp_path], rows, merge_suffix="")
    notes = tables.spread_notes(summaries, rows, "test/miou", scale=100, unit=" pts")
    assert len(notes) == 2
    assert notes[0].startswith("A vs B: test/miou differs by 1.0 pts, within their spread (± 2.0 and ± 2.0 pts, n = 3 and 3)")
    assert "one seed only" in notes[1] and "D" in notes[1] and "C" not in notes[1]
    assert summaries["a"]["test/miou"] == pytest.approx(0.50) and summaries["a"]["_n"] == 3
    assert summaries["a"]["epochs"] == 24  # not a stage metric: taken as is, not averaged


def test_table6_shows_mean_std_n_beside_the_paper_and_notes(tmp_path: Path) -> None:
    script = load_script("table6_ablation")
    for seed, (base, light) in enumerate([(0.548, 0.560), (0.518, 0.540), (0.530, 0.520)], start=1):
        write_run(tmp_path / "multirun" / f"y{seed}", "yolov8n_cpu", seed, 1_000 + seed, **{"test/map50": base, "test/map50_95": base / 2, "test/precision": 0.8, "test/recall": 0.5})
        write_run(tmp_path / "multirun" / f"l{seed}", "lightv8n_cpu", seed, 1_000 + seed, **{"test/map50": light, "test/map50_95": light / 2, "test/precision": 0.8, "test/recall": 0.5})
    out, json_out = tmp_path / "table6.md", tmp_path / "table6.json"
    assert script.main([str(tmp_path / "multirun"), "--out", str(out), "--json", str(json_out)]) == 0
    text = out.read_text()
    lines = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines() if line.startswith("| ")}
    base = [0.548, 0.518, 0.530]
    assert f"{np.mean(base):.3f} ± {np.std(base, ddof=1):.3f}" in lines["YOLOv8n"]
    assert "| 3 (1, 2, 3) |" in lines["YOLOv8n"] and "| 3 (1, 2, 3) |" in lines["Lightv8n"]
    assert "P, R, mAP50, mAP50-95 up" in lines["Lightv8n"]  # the paper's statement beside ours
    assert "YOLOv8n vs Lightv8n: test/map50 differs by" in text and "within their spread" in text
    records = {record["model"]: record for record in json.loads(json_out.read_text())}
    assert records["YOLOv8n"]["map50"] == pytest.approx(np.mean(base))
    assert records["YOLOv8n"]["map50_std"] == pytest.approx(np.std(base, ddof=1))
    assert records["YOLOv8n"]["seeds"] == [1, 2, 3] and len(records["YOLOv8n"]["runs"]) == 3


def test_table1_and_table4_pool_seeds_too(tmp_path: Path) -> None:
    table1 = load_script("table1_siamese")
    accuracies = [0.90, 0.92]
    for seed, accuracy in enumerate(accuracies):
        write_run(tmp_path / "t1" / str(seed), "siamese_yolov5_cpu", seed, 1_000 + seed, **{"test/accuracy": accuracy, "test/auc_roc": 0.95 + seed / 100})
    text = table1.build_table(tables.seed_summaries([tmp_path / "t1"], table1.ROWS, "t1"))
    row = next(line for line in text.splitlines() if line.startswith("| Siamese YOLOv5"))
    assert f"93.00% / {100 * np.mean(accuracies):.2f}% ± {100 * np.std(accuracies, ddof=1):.2f}" in row and "| 2 (0, 1) |" in row

    table4 = load_script("table4_baselines")
    for seed, value in enumerate([0.30, 0.34]):
        write_run(tmp_path / "t4" / str(seed), "yolov6n_cpu", seed, 1_000 + seed, **{"test/map50": value})
    out = tmp_path / "table4.md"
    assert table4.main([str(tmp_path / "t4"), "--out", str(out)]) == 0
    row = next(line for line in out.read_text().splitlines() if line.startswith("| YOLOv6n"))
    assert f"{np.mean([0.30, 0.34]):.3f} ± {np.std([0.30, 0.34], ddof=1):.3f}" in row and "| 2 (0, 1) |" in row


def test_table2_pools_seeds_and_lists_every_run_folder(tmp_path: Path) -> None:
    table2 = load_script("table2_segmentation")
    for seed, value in enumerate([0.40, 0.44, 0.42]):
        write_run(tmp_path / "multirun" / str(seed), "yolov5s_psp_cpu", seed, 1_000 + seed, **{"test/miou": value, "test/pixel_acc": 0.9})
    text = table2.build_table(tmp_path / "outputs", "_cpu", runs=[tmp_path / "multirun"])
    row = next(line for line in text.splitlines() if line.startswith("| yolov5s_psp_cpu"))
    assert f"| {100 * np.mean([0.40, 0.44, 0.42]):.1f} ± {100 * np.std([0.40, 0.44, 0.42], ddof=1):.1f} |" in row
    assert "| 73.5 |" in row and "| 3 (0, 1, 2) |" in row
    assert all(f"multirun/{seed}" in row for seed in range(3))
