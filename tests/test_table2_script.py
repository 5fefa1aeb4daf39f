"""scripts/table2_segmentation.py: rows from sweep folders, the newest run of a row wins, missing rows stay."""

from __future__ import annotations

import importlib.util
import json
import os

from vloc_train.run.spine import CONFIG_DIR


def load_script():
    spec = importlib.util.spec_from_file_location("table2_segmentation", CONFIG_DIR.parent / "scripts" / "table2_segmentation.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


def write_run(folder, experiment: str, miou: float, stamp: float) -> None:
    folder.mkdir(parents=True)
    path = folder / "metrics.json"
    path.write_text(json.dumps({"experiment": experiment, "test/miou": miou, "test/pixel_acc": 0.9, "params": 7_490_000, "gflops": 0.98}))
    os.utime(path, (stamp, stamp))


def test_rows_come_from_sweep_folders_and_the_newest_run_wins(tmp_path):
    script = load_script()
    sweep_a, sweep_b = tmp_path / "multirun" / "a", tmp_path / "multirun" / "b"
    write_run(sweep_a / "0", "yolov5s_psp_cpu", 0.40, 1_000)
    write_run(sweep_b / "0", "yolov5s_psp_cpu", 0.43, 2_000)
    write_run(sweep_b / "1", "yolov5s_bisenetv2_cpu", 0.38, 2_000)
    table = script.build_table(tmp_path / "outputs", "_cpu", include_camvid=True, runs=[sweep_a, sweep_b])
    rows = {line.split("|")[1].strip(): line for line in table.splitlines() if line.startswith("| yolov5")}
    assert "| 43.0 |" in rows["yolov5s_psp_cpu"] and "multirun/b/0" in rows["yolov5s_psp_cpu"]
    assert "| 38.0 |" in rows["yolov5s_bisenetv2_cpu"]
    assert "not run" in rows["yolov5s_deeplabv3p_cpu"] and "not run" in rows["yolov5s_psp_camvid_cpu"]
