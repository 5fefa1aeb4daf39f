"""Assembling the report: every paper table the given runs allow, each with its provenance and plots.

Training tables (I, II, 4, 6) are built by the same functions as their scripts, from the same
rows: ``vloc_train.run.tables.gather_runs`` pools each row's seeds (mean ± std, n) and leaves
out runs of another config with a note. System tables (III, object loops, positioning,
semantic map) are the outputs their scripts wrote, included as written with their figures.
A table with no run says so, with the command that would make it; nothing is filled in.
"""

from __future__ import annotations

import datetime as dt
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from vloc_train.report import curves
from vloc_train.report import table1_siamese as table1
from vloc_train.report import table2_segmentation as table2
from vloc_train.report import table4_baselines as table4
from vloc_train.report import table6_ablation as table6
from vloc_train.report.collect import NOT_RECORDED, Found, TrainingRun, newest
from vloc_train.report.page import Page, cell, demote_headings
from vloc_train.run import provenance, tables

SCRIPT = "vloc-report"


@dataclass(frozen=True)
class TrainingTable:
    key: str
    title: str
    rows: list[tuple[str, str]]
    merge_suffix: str
    paper_tag: str  # a run named after no row counts by its tags only if they name this paper too
    command: str  # what produces the runs (README "Reproduce the paper tables")
    plots: str  # "pairs": PR curves from the scores; "detection" / "segmentation": the runs' own figures (RUN_FIGURES)
    render: Callable[[dict[str, dict], dict[str, dict], str], str]


def _render_table1(summaries: dict[str, dict], bench: dict[str, dict], stage: str) -> str:
    return table1.build_table(summaries, stage)


def _render_table4(summaries: dict[str, dict], bench: dict[str, dict], stage: str) -> str:
    return table4.table_text(summaries, bench, stage)[0].split("\n", 2)[2]  # without the script's own heading


def _render_table6(summaries: dict[str, dict], bench: dict[str, dict], stage: str) -> str:
    return table6.table_text(summaries, bench, stage)[0].split("\n", 2)[2]


TRAINING_TABLES = [
    TrainingTable(
        "table1", "Table I (seed 000): Siamese backbones for loop closure", table1.ROWS, "_cpu", "seed000",
        "vloc-train -m experiment=siamese_yolov5_cpu,siamese_resnet_cpu,siamese_alexnet_cpu,siamese_googlenet_cpu seed=1,2,3",
        "pairs", _render_table1,
    ),
    TrainingTable(
        "table4", "Table 4 (seed 002): detection baselines on the markers set", table4.ROWS, "_cpu", "seed002",
        "vloc-train -m experiment=yolov3_tiny_cpu,yolov5n_markers_cpu,yolov6n_cpu,yolov7_tiny_cpu,yolov8n_cpu,lightv8n_cpu seed=1,2,3",
        "detection", _render_table4,
    ),
    TrainingTable(
        "table6", "Table 6 (seed 002): the Lightv8n ablation", table6.ROWS, "_cpu", "seed002",
        "vloc-train -m experiment=yolov8n_cpu,wiou_v8n_cpu,gdetect_v8n_cpu,trim_v8n_cpu,lightv8n_cpu seed=1,2,3",
        "detection", _render_table6,
    ),
]  # fmt: skip
TABLE2_PAPER_TAG = "seed003"
TABLE2_TITLE = "Table II (seed 003): segmentation heads on YOLOv5s"
TABLE2_COMMAND = ("vloc-train -m experiment=yolov5s_psp_cpu,yolov5s_deeplabv3p_cpu,yolov5s_bisenetv2_cpu,yolov5s_cpu,yolov5n_cpu,"
                  "yolov5s_psp_camvid_cpu seed=1,2,3")  # fmt: skip


@dataclass(frozen=True)
class SystemTable:
    kind: str
    title: str
    markdown_file: str
    figures: tuple[str, ...]  # glob patterns in the output folder
    paper: str
    command: str


SYSTEM_TABLES = [
    SystemTable(
        "localization", "Table III (seed 000): localisation drift with Siamese loop closures", "table3.md", ("sweep.png",),
        "Paper (seed 000 Table III, LSR 0.125 m, CSR 0.5 m): average drift Siamese YOLOv5 34.02 / 22.16 / 27.71 cm and Siamese "
        "ResNet 73.22 / 27.93 / 41.98 cm on the loop, figure-8 and S flights (the table's 'paper' column).",
        "python scripts/table3_localization.py --flight datasets/flight_paper --model YOLOv5=<siamese_yolov5>.onnx "
        "--model ResNet=<siamese_resnet>.onnx --out outputs/table3",
    ),
    SystemTable(
        "object_loops", "Object-level loop closure (seed 001)", "object_loops.md", ("pr_*.png", "visits.png"),
        "Paper (seed 001): loop if the mean same-class box IoU of frames with equal class strings exceeds 0.7-0.8; "
        "it reports no PR figures we could set beside these; precision matters more than recall.",
        "python scripts/object_loop_table.py --dataset datasets/objects_small --detector <objects_yolov8n_cpu>.onnx "
        "--siamese <siamese_yolov5_cpu>.onnx --out outputs/object_loops",
    ),
    SystemTable(
        "positioning", "Tables 8-9 (seed 002): marker positioning error", "table.md", ("positions.png",),
        "Paper (seed 002): positioning error < 5.5 cm on X, Y and Z with Lightv8nPnP (mean absolute error per axis).",
        "python scripts/positioning_table.py --data datasets/markers_small --detector YOLOv8nPnP=<yolov8n>.onnx "
        "--detector Lightv8nPnP=<lightv8n>.onnx --out outputs/positioning_table",
    ),
    SystemTable(
        "semantic_map", "Semantic map (seed 003)", "report.md", ("top_view_*.png",),
        "Paper (seed 003): a dense map from YOLOv5s-PSPNet masks, depth and poses, sky and invalid depth excluded (Fig. 4); "
        "it gives no map accuracy figures, so ours stand alone.",
        "python scripts/eval_semantic_map.py --data datasets/segmentation_3d_paper --sequence test --model <yolov5s_psp>.onnx "
        "--out outputs/map_eval",
    ),
]  # fmt: skip


# Per-row figures the runs draw themselves (the newest run of each row): plots kind -> (plots/<stage>_FILE, what it shows).
RUN_FIGURES = {"detection": ("pr_curve.png", "PR curves per class at IoU 0.5"), "segmentation": ("iou_per_class.png", "IoU per class")}


def _fmt_seconds(value: float | None) -> str:
    return NOT_RECORDED if value is None else f"{value:.1f}"


def _short_sha(sha: str) -> str:
    if sha == NOT_RECORDED:
        return sha
    dirty = sha.endswith("-dirty")
    return sha.removesuffix("-dirty")[:10] + (" (dirty)" if dirty else "")


def _hash_text(run: TrainingRun) -> str:
    checked = {True: " (resolved.yaml agrees)", False: " (resolved.yaml DISAGREES)", None: ""}[run.provenance.config_hash_checked]
    return run.provenance.config_hash + checked


def provenance_table(entries: Sequence[tuple[str, TrainingRun]]) -> str:
    """One line per run: where each number of the table above came from."""
    lines = [
        "| row | seed | run folder | command | config hash | git commit | machine | torch threads | CPU s | wall s | epochs |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, run in entries:
        p = run.provenance
        lines.append(
            f"| {cell(label)} | {cell(run.seed)} | `{cell(run.directory)}` | `{cell(p.command)}` | {cell(_hash_text(run))} | "
            f"{cell(_short_sha(p.git_sha))} | {cell(p.host)} | {cell(p.threads)} | {_fmt_seconds(p.cpu_s)} | "
            f"{_fmt_seconds(p.duration_s)} | {cell(run.metrics.get('epochs', '-'))} |"
        )
    return "\n".join(lines) + "\n"


def _missing(page: Page, title: str, command: str, why: str = "") -> None:
    page.text(f"## {title}\n\n**Not in these runs.**{(' ' + why) if why else ''} It is made by:\n\n```\n{command}\n```")


def candidate_files(runs: Sequence[TrainingRun], rows: Sequence[tuple[str, str]], merge_suffix: str, paper_tag: str) -> list[Path]:
    """The runs a table may pool: named after one of its rows, or tagged with the table's paper
    (``tables.gather_runs`` then keeps those whose tags also name a row)."""
    names = {name for name, _ in rows}
    kept = []
    for run in runs:
        name = run.experiment.removesuffix(merge_suffix) if merge_suffix else run.experiment
        if name in names or paper_tag in (run.metrics.get("tags") or []):
            kept.append(run.directory / "metrics.json")
    return kept


def _bench(found: Found, bench: Path | None, imgsz: int | None) -> tuple[dict[str, dict], Path | None]:
    chosen = bench or (max(found.bench_files, key=lambda path: path.stat().st_mtime) if found.bench_files else None)
    return tables.bench_rows(chosen, imgsz), chosen


def _training_section(page: Page, spec_title: str, rows: list[tuple[str, str]], gathered: dict[str, tables.RowRuns],
                      runs_by_file: dict[str, TrainingRun], table_text: str, plots: str, key: str, stage: str) -> list[str]:  # fmt: skip
    """The table, its provenance, curves and PR plots; returns the files of the runs it used."""
    labels = dict(rows)
    page.text(f"## {spec_title}\n\n{table_text}")
    entries = [(labels[name], runs_by_file[file]) for name, _ in rows if name in gathered for file in gathered[name].files]
    page.text("### Provenance of each row\n\n" + provenance_table(entries))
    unchecked = [labels[name] for name, _ in rows if name in gathered and gathered[name].n > 1
                 and any(run.get("config_hash_without_seed") is None for run in gathered[name].runs)]  # fmt: skip
    if unchecked:
        page.text("**Caution:** " + ", ".join(unchecked) + " pool runs recorded before `config_hash_without_seed` existed; "
                  "their configs could not be compared, so such a row may mix settings (see the commands and epochs above).")  # fmt: skip
    left_out = [item for name, _ in rows if name in gathered for item in gathered[name].left_out]
    if left_out:
        page.text("Runs left out of the rows (another config than the row's newest run, or a seed run again):\n\n"
                  + "".join(f"- `{item}`\n" for item in left_out))  # fmt: skip
    run_curves = [curves.run_curves(run.directory, f"{label} seed {run.seed}", run.metrics.get("monitor")) for label, run in entries]
    png = curves.training_curves_png(run_curves, f"{spec_title}: training curves")
    sources = sorted({run.source for run in run_curves})
    if png:
        page.figure(f"{key}_curves.png", png, f"{spec_title}: training curves of every run in the table (from {', '.join(sources)} logs)")
    else:
        page.text("No training curves: the runs logged no scalars (no csv/ or tensorboard/ folder).")
    if plots == "pairs":
        scores = [(f"{label} seed {run.seed}", run.directory / "plots" / f"{stage}_scores.csv") for label, run in entries]
        scores = [(label, path) for label, path in scores if path.is_file()]
        pr = curves.pairs_pr_png(scores, f"{stage} pairs: precision against recall over the distance threshold") if scores else None
        if pr:
            page.figure(f"{key}_pr.png", pr, f"{spec_title}: PR curves of the {stage} pairs, recomputed from each run's plots/{stage}_scores.csv")
    elif plots in RUN_FIGURES:
        file_name, what = RUN_FIGURES[plots]
        for name, label in rows:
            if name not in gathered:
                continue
            newest_run = runs_by_file[gathered[name].summary()["_file"]]
            figure = newest_run.directory / "plots" / f"{stage}_{file_name}"
            if figure.is_file():
                page.figure(f"{key}_{name}_{file_name}", figure.read_bytes(),
                            f"{label}: {stage} {what} (run {newest_run.directory}, seed {newest_run.seed})")  # fmt: skip
    return [file for name in gathered for file in gathered[name].files]


def _system_provenance(kind: str, folder: Path) -> str:
    """What the system output itself records about how it was made."""
    written = dt.datetime.fromtimestamp(max(path.stat().st_mtime for path in folder.iterdir() if path.is_file()), dt.timezone.utc)
    items = [f"folder `{folder}`", f"written {written:%Y-%m-%d %H:%M} UTC"]
    try:
        if kind == "localization":
            data = json.loads((folder / "table3.json").read_text())
            environment = data.get("environment") or {}
            items += [f"command `{data.get('command', NOT_RECORDED)}`", f"git commit {_short_sha(str(environment.get('git_sha', NOT_RECORDED)))}",
                      f"machine {environment.get('machine', NOT_RECORDED)}", f"wall {_fmt_seconds(data.get('wall_s'))} s"]  # fmt: skip
        elif kind == "object_loops":
            data = json.loads((folder / "object_loops.json").read_text())
            items += [f"dataset `{data.get('dataset')}` split {data.get('split')}", f"detector `{data.get('detector')}`",
                      f"Siamese `{data.get('siamese')}`", f"wall {_fmt_seconds(data.get('seconds'))} s"]  # fmt: skip
        elif kind == "positioning":
            data = json.loads((folder / "table.json").read_text())
            items += [f"data `{data.get('data')}` split {data.get('split')}, {data.get('frames')} frames"]
            items += [f"{name}: `{row.get('source')}` (exported_from {row.get('exported_from')})"
                      for name, row in data.get("rows", {}).items() if row.get("exported_from")]  # fmt: skip
        elif kind == "semantic_map":
            data = json.loads((folder / "metrics.json").read_text())
            items += [f"data `{data.get('data')}` sequence {data.get('sequence')}, {data.get('frames')} frames"]
            if data.get("segmentation"):
                items.append(f"segmentation {json.dumps(data['segmentation'])}")
    except (OSError, json.JSONDecodeError) as error:
        items.append(f"(its JSON could not be read: {error})")
    return "Provenance: " + "; ".join(items) + "."


def build_report(found: Found, inputs: Sequence[Path], stage: str = "test", bench: Path | None = None,
                 bench_imgsz: int | None = None) -> Page:  # fmt: skip
    """The whole page for what ``collect`` found under ``inputs``."""
    page = Page("vloc experiment report")
    now = dt.datetime.now(dt.timezone.utc)
    runs_by_file = found.run_by_file()
    bench_table, bench_file = _bench(found, bench, bench_imgsz)
    page.text(
        f"Generated {now:%Y-%m-%d %H:%M} UTC by `{SCRIPT}` at commit {_short_sha(provenance.git_sha())} from "
        + ", ".join(f"`{path}`" for path in inputs)
        + f": {len(found.runs)} training run(s), {sum(len(v) for v in found.systems.values())} system-table output(s), "
        f"{len(found.evaluations)} evaluation(s). Metrics of the {stage} split. "
        f"Costs (FPS, size) from {f'`{bench_file}`' if bench_file else 'no bench.json (pass --bench)'}.\n\n"
        "Ours: mean ± sample std over the seeds of a row (n in 'seeds'); a row holds one run per seed (the newest run of "
        "each), all with the row's newest config. The paper's figures stand beside ours in each table."
    )
    status: list[str] = []
    used: set[str] = set()
    contents_at = len(page.blocks)  # the contents list goes here once every section is known
    for spec in TRAINING_TABLES:
        candidates = candidate_files(found.runs, spec.rows, spec.merge_suffix, spec.paper_tag)
        gathered = tables.gather_runs(candidates, spec.rows, SCRIPT, spec.merge_suffix, spec.paper_tag) if candidates else {}
        if not gathered:
            _missing(page, spec.title, spec.command, "No run of its rows (" + ", ".join(name for name, _ in spec.rows) + ").")
            status.append(f"- {spec.title}: **not in these runs**")
            continue
        summaries = {name: row.summary() for name, row in gathered.items()}
        text = spec.render(summaries, bench_table, stage)
        used.update(_training_section(page, spec.title, spec.rows, gathered, runs_by_file, text, spec.plots, spec.key, stage))
        status.append(f"- {spec.title}: {len(gathered)} of {len(spec.rows)} rows, {sum(row.n for row in gathered.values())} run(s)")
    any_table2 = False
    for suffix in ("_cpu", ""):
        rows = table2.row_names(suffix)
        candidates = candidate_files(found.runs, rows, "", TABLE2_PAPER_TAG)
        gathered = tables.gather_runs(candidates, rows, SCRIPT, merge_suffix="", paper_tag=TABLE2_PAPER_TAG) if candidates else {}
        if not gathered:
            continue
        any_table2 = True
        summaries = {name: row.summary() for name, row in gathered.items()}
        title = f"{TABLE2_TITLE} ({'CPU-sized rows' if suffix else 'paper-scale rows'})"
        text = table2.render_table(summaries, Path.cwd() / "outputs", suffix)
        used.update(_training_section(page, title, rows, gathered, runs_by_file, text, "segmentation", f"table2{suffix}", stage))
        status.append(f"- {title}: {len(gathered)} of {len(rows)} rows, {sum(row.n for row in gathered.values())} run(s)")
    if not any_table2:
        _missing(page, TABLE2_TITLE, TABLE2_COMMAND, "No run of its rows (yolov5s_psp_cpu, yolov5s_deeplabv3p_cpu, ...).")
        status.append(f"- {TABLE2_TITLE}: **not in these runs**")
    for spec in SYSTEM_TABLES:
        folders = sorted(found.systems.get(spec.kind, []), key=lambda path: -(path / spec.markdown_file).stat().st_mtime
                         if (path / spec.markdown_file).is_file() else 0)  # fmt: skip
        folders = [folder for folder in folders if (folder / spec.markdown_file).is_file()]
        if not folders:
            _missing(page, spec.title, spec.command)
            status.append(f"- {spec.title}: **not in these runs**")
            continue
        page.text(f"## {spec.title}\n\n{spec.paper}" + (f" {len(folders)} outputs, newest first." if len(folders) > 1 else ""))
        for folder in folders:
            if len(folders) > 1:
                page.text(f"### `{folder}`")
            page.text(demote_headings((folder / spec.markdown_file).read_text(), 3))
            page.text(_system_provenance(spec.kind, folder))
            for pattern in spec.figures:
                for figure in sorted(folder.glob(pattern)):
                    page.figure(f"{spec.kind}_{folder.name}_{figure.name}", figure.read_bytes(), f"{spec.title}: {figure.name} ({folder})")
        status.append(f"- {spec.title}: {len(folders)} output(s)" + (f", newest `{newest(folders, spec.markdown_file)}`" if folders else ""))
    page.blocks.insert(contents_at, "## Contents\n\n" + "\n".join(status) + "\n")
    others = [run for run in found.runs if str(run.directory / "metrics.json") not in used]
    if others or found.evaluations:
        page.text("## Other runs (no table row)\n\nDebug runs (`*_debug_fdr` ...), experiments of no paper table, runs left out "
                  "of a row and `vloc-eval` folders. Their monitored metric and provenance:")  # fmt: skip
        if others:
            lines = ["| experiment | monitored metric | value |", "|---|---|---|"]
            for run in others:
                monitor = run.metrics.get("monitor")
                value = run.metrics.get(monitor) if monitor else None
                lines.append(f"| {cell(run.experiment)} | {cell(monitor or '-')} | {'-' if not isinstance(value, int | float) else f'{value:.4f}'} |")
            page.text("\n".join(lines) + "\n\n" + provenance_table([(run.experiment, run) for run in others]))
        if found.evaluations:
            page.text("Evaluations (`vloc-eval`): " + ", ".join(f"`{folder}`" for folder in found.evaluations))
    print(f"{SCRIPT}: " + "; ".join(line.removeprefix("- ") for line in status), file=sys.stderr)
    return page
