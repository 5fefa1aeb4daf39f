"""vloc-report: one Markdown + HTML page of every paper table the runs allow, with provenance and plots.

Fast tests build run folders in tmp_path with the files vloc-train writes (metrics.json,
.hydra/hydra.yaml and resolved.yaml, csv/metrics.csv, plots/test_scores.csv) and the outputs
of the system-table scripts; the slow test trains two real tiny Siamese runs and reports them.
"""

from __future__ import annotations

import base64
import json
import re
import statistics
from pathlib import Path

import numpy as np
import pytest
import yaml
from spine_run import cli, inprocess

from vloc_train.cli.report import main as report_main
from vloc_train.report import curves
from vloc_train.report.collect import NOT_RECORDED, collect
from vloc_train.run import provenance
from vloc_train.run.spine import CONFIG_DIR

REPO = CONFIG_DIR.parent
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _tiny_png() -> bytes:
    import cv2

    ok, encoded = cv2.imencode(".png", np.full((4, 4, 3), 200, np.uint8))
    assert ok
    return encoded.tobytes()


def make_run(root: Path, experiment: str, seed: int, stage_metrics: dict[str, float], *, task: str = "detect",
             tags: list[str] | None = None, monitor: str = "val/map50_95", seedless: str | None = "abc", machine: bool = True,
             overrides: list[str] | None = None, scores: list[tuple[int, float]] | None = None) -> Path:  # fmt: skip
    """A run folder as vloc-train leaves it (the files the report reads)."""
    run = root / f"{experiment}_{seed}"
    (run / ".hydra").mkdir(parents=True)
    resolved = {"seed": seed, "experiment_name": experiment, "model": {"lr": 0.01}, "paths": {"output_dir": str(run)}}
    config_hash = provenance.config_hash(resolved)
    header = f"# config_hash: {config_hash}\n"
    (run / ".hydra" / provenance.RESOLVED_CONFIG).write_text(header + yaml.safe_dump(resolved))
    task_overrides = overrides if overrides is not None else [f"experiment={experiment}", f"seed={seed}"]
    (run / ".hydra" / "hydra.yaml").write_text(yaml.safe_dump({"hydra": {"job": {"name": "train"}, "overrides": {"hydra": [], "task": task_overrides}}}))
    metrics = {
        **stage_metrics, "experiment": experiment, "task": task, "seed": seed, "tags": tags or [], "monitor": monitor,
        "config_hash": config_hash, "config_hash_without_seed": seedless, "git_sha": "0123456789abcdef0123", "epochs": 2,
        "duration_s": 12.5, "params": 1_000_000, "gflops": 1.5,
    }  # fmt: skip
    if seedless is None:  # a run recorded before the seedless hash existed
        del metrics["config_hash_without_seed"]
    if machine:
        metrics.update(cpu_s=20.25, machine={"host": "testhost", "torch_threads": 2, "omp_num_threads": "2", "cpu_count": 4})
    (run / "metrics.json").write_text(json.dumps(metrics))
    (run / "csv").mkdir()
    (run / "csv" / "metrics.csv").write_text(
        f"epoch,step,train/loss_step,val/loss,{monitor}\n0,4,2.0,,\n0,9,1.5,,\n0,9,,1.2,0.30\n1,14,1.0,,\n1,19,,0.9,0.45\n"
    )
    if scores:
        (run / "plots").mkdir()
        (run / "plots" / "test_scores.csv").write_text(
            "image_a,image_b,label,distance\n" + "".join(f"a{i}.png,b{i}.png,{label},{distance}\n" for i, (label, distance) in enumerate(scores))
        )
    return run


def _report(tmp_path: Path, *paths: Path, extra: tuple[str, ...] = ()) -> tuple[int, str, str, Path]:
    out = tmp_path / "report"
    code, stdout, stderr = inprocess(report_main, [*map(str, paths), "--out", str(out), *extra], tmp_path)
    return code, stdout, stderr, out


def _section(markdown: str, title_start: str) -> str:
    start = markdown.index(f"## {title_start}")
    following = markdown.find("\n## ", start + 3)
    return markdown[start: following if following != -1 else None]


def test_table6_rows_pool_the_seeds_with_provenance_and_the_paper_beside(tmp_path: Path) -> None:
    runs = tmp_path / "multirun"
    map50 = {1: 0.51, 2: 0.55, 3: 0.56}
    for seed, value in map50.items():
        make_run(runs, "yolov8n_cpu", seed, {"test/map50": value, "test/map50_95": value / 2, "test/precision": 0.7, "test/recall": 0.6},
                 tags=["seed002", "table6", "YOLOv8n", "cpu"])  # fmt: skip
    make_run(runs, "lightv8n_cpu", 1, {"test/map50": 0.60, "test/map50_95": 0.3, "test/precision": 0.8, "test/recall": 0.7},
             tags=["seed002", "table6", "Lightv8n", "cpu"], machine=False)  # fmt: skip
    code, stdout, stderr, out = _report(tmp_path, runs)
    assert code == 0, stderr
    markdown = (out / "report.md").read_text()
    table6 = _section(markdown, "Table 6")
    values = list(map50.values())
    expected = f"{statistics.fmean(values):.3f} ± {statistics.stdev(values):.3f}"  # sample std, n - 1
    yolo_row = next(line for line in table6.splitlines() if line.startswith("| YOLOv8n |"))
    assert expected in yolo_row and "3 (1, 2, 3)" in yolo_row
    assert "P, R, mAP50, mAP50-95 up; params -72%" in table6  # the paper's statement beside ours
    # One provenance line per run, each field as the run recorded it.
    lines = [line for line in table6.splitlines() if line.startswith("| YOLOv8n | ")][1:]
    assert len(lines) == 3
    seed2 = next(line for line in lines if line.split(" | ")[1] == "2")
    assert "`vloc-train experiment=yolov8n_cpu seed=2`" in seed2
    assert "(resolved.yaml agrees)" in seed2 and "0123456789 " in seed2
    assert "testhost" in seed2 and "2 (OMP_NUM_THREADS=2, 4 CPUs)" in seed2 and "| 20.2 |" in seed2 and "| 12.5 |" in seed2
    light = next(line for line in table6.splitlines() if line.startswith("| Lightv8n | 1 |"))
    assert light.count(NOT_RECORDED) == 3  # machine, threads, CPU time: absent from an older metrics.json
    assert "figures/table6_curves.png" in table6
    # Table 4 shares the YOLOv8n and Lightv8n rows; Table I has none.
    assert "4 (seed 002)" in markdown and "2 of 6 rows" in markdown
    table1 = _section(markdown, "Table I")
    assert "**Not in these runs.**" in table1 and "vloc-train -m experiment=siamese_yolov5_cpu" in table1
    assert "report:" in stdout


def test_bench_json_fills_the_cost_columns_at_the_size_asked(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    make_run(runs, "yolov8n_cpu", 1, {"test/map50": 0.5, "test/map50_95": 0.25}, tags=["seed002"])
    def bench_row(imgsz: int, fps: float) -> dict:
        return {"model": "yolov8n", "imgsz": [imgsz, imgsz], "params": 3_000_000, "params_fused": 2_990_000, "size_mb": 12.0,
                "gflops": 8.7, "onnxruntime": {"latency_ms_infer": 10.0, "fps": fps}}  # fmt: skip
    bench = tmp_path / "bench" / "bench.json"
    bench.parent.mkdir()
    bench.write_text(json.dumps({"git_sha": "x", "threads": 2, "rows": [bench_row(640, 11.5), bench_row(320, 42.5)]}))
    code, _, stderr, out = _report(tmp_path, runs, extra=("--bench", str(bench), "--bench-imgsz", "320"))
    assert code == 0, stderr
    markdown = (out / "report.md").read_text()
    row = next(line for line in _section(markdown, "Table 6").splitlines() if line.startswith("| YOLOv8n |"))
    assert "| 42.5 |" in row and "| 11.5 |" not in row
    assert f"`{bench}`" in markdown
    # Found under the paths without --bench: the first row per model.
    code, _, stderr, out = _report(tmp_path, runs, tmp_path / "bench")
    assert code == 0, stderr
    row = next(line for line in _section((out / "report.md").read_text(), "Table 6").splitlines() if line.startswith("| YOLOv8n |"))
    assert "| 11.5 |" in row


def test_a_row_pooling_runs_without_the_seedless_hash_carries_a_caution(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    make_run(runs, "lightv8n_cpu", 0, {"test/map50": 0.4}, tags=["seed002"], seedless=None)
    make_run(runs, "lightv8n_cpu", 1, {"test/map50": 0.5}, tags=["seed002"])
    make_run(runs, "yolov8n_cpu", 1, {"test/map50": 0.5}, tags=["seed002"])
    make_run(runs, "yolov8n_cpu", 2, {"test/map50": 0.6}, tags=["seed002"])
    code, _, stderr, out = _report(tmp_path, runs)
    assert code == 0, stderr
    caution = next(line for line in _section((out / "report.md").read_text(), "Table 6").splitlines() if line.startswith("**Caution:**"))
    assert "Lightv8n" in caution and "YOLOv8n" not in caution


def test_a_changed_resolved_config_is_flagged(tmp_path: Path) -> None:
    run = make_run(tmp_path / "runs", "yolov8n_cpu", 1, {"test/map50": 0.5}, tags=["seed002"])
    resolved = run / ".hydra" / provenance.RESOLVED_CONFIG
    resolved.write_text(resolved.read_text().replace("lr: 0.01", "lr: 0.02"))
    code, _, stderr, out = _report(tmp_path, tmp_path / "runs")
    assert code == 0, stderr
    assert "(resolved.yaml DISAGREES)" in (out / "report.md").read_text()


def test_other_papers_detectors_and_debug_runs_are_no_rows(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    # objects_yolov8n_cpu carries the model's name as a tag (seed 001's detector): not the Table 6 YOLOv8n row.
    make_run(runs, "objects_yolov8n_cpu", 100, {"test/map50": 0.39}, tags=["seed001", "objects", "YOLOv8n", "cpu"])
    make_run(runs, "yolov8n_cpu_debug_fdr", 0, {"test/map50": 0.01}, tags=["seed002", "table6", "YOLOv8n", "cpu"])
    code, _, stderr, out = _report(tmp_path, runs)
    assert code == 0, stderr
    markdown = (out / "report.md").read_text()
    assert "**Not in these runs.**" in _section(markdown, "Table 6")
    others = _section(markdown, "Other runs")
    assert "objects_yolov8n_cpu" in others and "yolov8n_cpu_debug_fdr" in others


def test_html_is_self_contained_and_says_what_the_markdown_says(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    scores = [(1, 0.1), (1, 0.4), (0, 0.5), (1, 0.7), (0, 1.2), (0, 1.5)]
    for seed in (1, 2):
        make_run(runs, "siamese_yolov5_cpu", seed, {"test/accuracy": 0.9 + seed / 100, "test/auc_roc": 0.95}, task="siamese",
                 tags=["seed000", "table1"], monitor="val/auc_roc", scores=scores)  # fmt: skip
    stale = tmp_path / "report" / "figures" / "table9_from_an_earlier_report.png"
    stale.parent.mkdir(parents=True)
    stale.write_bytes(_tiny_png())
    code, _, stderr, out = _report(tmp_path, runs)
    assert not stale.exists()  # an earlier report's figure in the same folder is removed
    assert code == 0, stderr
    markdown, page = (out / "report.md").read_text(), (out / "report.html").read_text()
    referenced = re.findall(r"\]\((figures/[^)]+\.png)\)", markdown)
    assert {"figures/table1_curves.png", "figures/table1_pr.png"} <= set(referenced)
    assert all((out / name).read_bytes().startswith(PNG_MAGIC) for name in referenced)
    embedded = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    assert len(embedded) == len(referenced)
    assert all(base64.b64decode(data).startswith(PNG_MAGIC) for data in embedded)
    assert 'src="figures/' not in page and "<table>" in page and "91.50% ± 0.71" in page
    assert not list(out.rglob("*.tmp"))  # written atomically: no temporary files left


def test_system_tables_are_included_with_their_figures_and_missing_ones_named(tmp_path: Path) -> None:
    table3 = tmp_path / "outputs" / "table3"
    table3.mkdir(parents=True)
    (table3 / "table3.json").write_text(json.dumps({"table": [], "command": "python scripts/table3_localization.py --out x",
                                                    "environment": {"git_sha": "feedbeef" * 5, "machine": "x86_64"}, "wall_s": 3.0}))  # fmt: skip
    (table3 / "table3.md").write_text("# Drift\n\n| flight | drift |\n|---|---|\n| loop | 1.09 |\n")
    (table3 / "sweep.png").write_bytes(_tiny_png())
    positioning = tmp_path / "outputs" / "positioning_table"
    positioning.mkdir()
    (positioning / "table.json").write_text(json.dumps({"data": "d", "split": "test", "frames": 3, "rows": {"oracle corners": {"err_3d_cm": 1.0}}}))
    (positioning / "table.md").write_text("| row | 3D (cm) |\n|---|---|\n| oracle corners | 1.00 |\n")
    code, _, stderr, out = _report(tmp_path, tmp_path / "outputs")
    assert code == 0, stderr
    markdown = (out / "report.md").read_text()
    localization = _section(markdown, "Table III")
    assert "#### Drift" in localization and "| loop | 1.09 |" in localization  # included as written, headings nested
    assert "command `python scripts/table3_localization.py --out x`" in localization and "feedbeefFe"[:8] in localization
    assert "figures/localization_table3_sweep.png" in localization and "34.02" in localization
    assert "| oracle corners | 1.00 |" in _section(markdown, "Tables 8-9")
    for missing in ("Object-level loop closure", "Semantic map", "Table I ", "Table II"):
        assert "**Not in these runs.**" in _section(markdown, missing)


def test_curves_read_the_csv_log_and_fall_back_to_tensorboard(tmp_path: Path) -> None:
    run = make_run(tmp_path, "yolov8n_cpu", 1, {"test/map50": 0.5})
    scalars = curves.read_csv_scalars(run / "csv" / "metrics.csv")
    assert scalars["train/loss_step"][0].tolist() == [4, 9, 14] and scalars["train/loss_step"][1].tolist() == [2.0, 1.5, 1.0]
    assert scalars["val/map50_95"][1].tolist() == [0.30, 0.45]
    from torch.utils.tensorboard import SummaryWriter

    board = tmp_path / "tb_run"
    writer = SummaryWriter(log_dir=str(board / "tensorboard"))
    for step, value in ((0, 3.0), (5, 2.5), (10, 1.25)):
        writer.add_scalar("train/loss_step", value, step)
    writer.close()
    read = curves.run_curves(board, "tb", None)
    assert read.source == "tensorboard"
    assert read.scalars["train/loss_step"][0].tolist() == [0, 5, 10] and read.scalars["train/loss_step"][1].tolist() == [3.0, 2.5, 1.25]
    png = curves.training_curves_png([read, curves.run_curves(run, "csv", "val/map50_95")], "t")
    assert png is not None and png.startswith(PNG_MAGIC)
    assert curves.training_curves_png([curves.RunCurves("empty", {}, "none", None)], "t") is None


def test_pair_scores_with_other_columns_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "scores.csv"
    path.write_text("a,b,score\nx,y,0.5\n")
    with pytest.raises(ValueError, match="label and distance"):
        curves.read_pair_scores(path)


def test_a_missing_path_or_one_without_runs_is_refused_in_one_line(tmp_path: Path) -> None:
    code, _, stderr, _ = _report(tmp_path, tmp_path / "nowhere")
    assert code == 2 and stderr.strip() == f"vloc-report: error: {tmp_path / 'nowhere'}: no such file or folder"
    (tmp_path / "empty").mkdir()
    code, _, stderr, _ = _report(tmp_path, tmp_path / "empty")
    assert code == 2 and "holds no runs" in stderr and len(stderr.strip().splitlines()) == 1
    broken = tmp_path / "broken" / "run"
    broken.mkdir(parents=True)
    (broken / "metrics.json").write_text("{not json")
    code, _, stderr, _ = _report(tmp_path, tmp_path / "broken")
    assert code == 2 and "not valid JSON" in stderr and str(broken / "metrics.json") in stderr
    assert not (tmp_path / "report").exists()  # nothing written on a refused input


def test_collect_tells_evaluations_from_training_runs(tmp_path: Path) -> None:
    run = make_run(tmp_path / "runs", "siamese_yolov5_cpu", 0, {"test/accuracy": 0.9}, task="siamese")
    evaluation = tmp_path / "runs" / "eval"
    evaluation.mkdir()
    (evaluation / "metrics.json").write_text(json.dumps({"task": "siamese", "experiment": "siamese_yolov5_cpu", "checkpoint": "x.ckpt"}))
    found = collect([tmp_path / "runs"])
    assert [found_run.directory for found_run in found.runs] == [run]
    assert found.evaluations == [evaluation]
    # A folder inside another path given is no error, and its run counts once.
    found = collect([tmp_path / "runs", run])
    assert [found_run.directory for found_run in found.runs] == [run]


def test_help_teaches_with_examples() -> None:
    result = cli("vloc-report", "--help", cwd=REPO)
    assert result.returncode == 0
    assert "Examples:" in result.stdout and "vloc-report outputs/" in result.stdout and "not in these runs" in result.stdout


@pytest.mark.slow
def test_report_of_two_real_tiny_siamese_runs(tmp_path: Path) -> None:
    limits = ["trainer.max_epochs=1", "++trainer.limit_train_batches=2", "++trainer.limit_val_batches=2", "++trainer.limit_test_batches=2"]
    trained = cli("vloc-train", "-m", "experiment=siamese_yolov5_cpu", "seed=1,2", *limits, "export_onnx=false",
                  f"paths.data_dir={REPO / 'datasets'}", f"hydra.sweep.dir={tmp_path / 'multirun'}", cwd=tmp_path, timeout=600)  # fmt: skip
    assert trained.returncode == 0, trained.stderr[-3000:]
    result = cli("vloc-report", str(tmp_path / "multirun"), "--out", str(tmp_path / "report"), cwd=tmp_path, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    markdown = (tmp_path / "report" / "report.md").read_text()
    table1 = _section(markdown, "Table I")
    row = next(line for line in table1.splitlines() if line.startswith("| Siamese YOLOv5 |"))
    accuracies = [json.loads((tmp_path / "multirun" / job / "metrics.json").read_text())["test/accuracy"] for job in ("0", "1")]
    assert f"{100 * statistics.fmean(accuracies):.2f}% ± {100 * statistics.stdev(accuracies):.2f}" in row and "2 (1, 2)" in row
    provenance_lines = [line for line in table1.splitlines() if line.startswith("| Siamese YOLOv5 | ")][1:]
    assert len(provenance_lines) == 2
    for line in provenance_lines:
        assert "vloc-train experiment=siamese_yolov5_cpu seed=" in line and "(resolved.yaml agrees)" in line
        assert "OMP_NUM_THREADS=" in line and NOT_RECORDED not in line
    # The PR figure's AP is recomputed from the saved scores: the run's own test/auc_pr, to the scores' rounding.
    from vloc_train.metrics.pairs import average_precision

    for job in ("0", "1"):
        labels, distances = curves.read_pair_scores(tmp_path / "multirun" / job / "plots" / "test_scores.csv")
        recorded = json.loads((tmp_path / "multirun" / job / "metrics.json").read_text())["test/auc_pr"]
        assert average_precision(labels, distances) == pytest.approx(recorded, abs=1e-3)
    assert (tmp_path / "report" / "figures" / "table1_curves.png").is_file() and (tmp_path / "report" / "figures" / "table1_pr.png").is_file()
    assert "data:image/png;base64," in (tmp_path / "report" / "report.html").read_text()
