#!/usr/bin/env python
"""Seed 000 Table III by one command: average drift of VO alone, ``reset`` and ``graph`` on the three flights.

For each trajectory (loop 24 m, figure-8 42.5 m, S 22 m) of a synthetic flight set
(``vloc-data generate flight``) and each Siamese model: build the keyframe map of the
learning pass at LSR (``vloc-runtime map-build``), fly the localization pass with
``vloc-runtime localize`` at CSR with ``--correction none`` (VO alone; model-independent,
run once per flight), ``reset`` and ``graph`` (verified loops), and ``reset`` by seed 000's
own rule (``--no-verify --search-radius 0``: snap to the best embedding match), and tabulate the average drift (mean
Euclidean distance between estimated and true camera positions over the flight's frames,
no alignment, in cm), the drift at the flight's end, the loops accepted / queried, the
paper's figure for the model and the goal (corrected drift <= half the paper's Siamese
YOLOv5 figure, and never above VO alone).

Then a CSR x LSR sweep (one model, ``graph`` by default): maps sub-sampled to each LSR from
the learning pass, queries every CSR metres; plots average drift against network calls per
metre and CPU seconds per metre (``sweep.png``).

Writes ``OUT/table3.md``, ``OUT/table3.json``, ``OUT/sweep.json``, ``OUT/sweep.png`` (atomic),
with every map under ``OUT/maps/`` and every run under ``OUT/runs/``.

    vloc-data generate flight --size paper --out datasets/flight_paper
    python scripts/table3_localization.py --flight datasets/flight_paper \\
        --model YOLOv5=outputs/.../siamese_yolov5_cpu.onnx --model ResNet=outputs/.../siamese_resnet_cpu.onnx \\
        --out outputs/table3
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import platform
import subprocess
import sys
import time
from pathlib import Path

from vloc_runtime.cli import main as runtime_main
from vloc_runtime.formats import atomic_write_bytes, atomic_write_text

TRAJECTORIES = ("loop", "figure8", "s_shape")
NAMES = {"loop": "loop (24 m)", "figure8": "figure-8 (42.5 m)", "s_shape": "S (22 m)"}
# Seed 000, Table III: average drift in cm at LSR 0.125 m, CSR 0.5 m.
PAPER_CM = {
    "yolov5": {"loop": 34.02, "figure8": 22.16, "s_shape": 27.71},
    "resnet": {"loop": 73.22, "figure8": 27.93, "s_shape": 41.98},
}
GOAL_FRACTION = 0.5  # of the paper's Siamese YOLOv5 figure
CORRECTIONS = ("reset", "graph")
# Column name -> localize options. reset / graph verify each loop (a metric pose) and gate the
# candidates to 3 m around the estimate; reset_paper is seed 000's own rule: snap to the pose of
# the best embedding match under the threshold, anywhere in the map, without verification.
RUNS = {"reset": ("reset", []), "graph": ("graph", []),
        "reset_paper": ("reset", ["--no-verify", "--search-radius", "0"])}  # fmt: skip


def paper_row(label: str) -> str | None:
    lowered = label.lower()
    return next((key for key in PAPER_CM if key in lowered), None)


def parse_models(items: list[str]) -> dict[str, Path]:
    models = {}
    for item in items:
        label, sep, path = item.partition("=")
        if not sep or not label or not path:
            raise SystemExit(f"--model {item!r}: expected LABEL=path/to/model.onnx")
        if not Path(path).is_file():
            raise SystemExit(f"--model {item!r}: {path} not found")
        models[label] = Path(path)
    return models


def floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def run_runtime(arguments: list[str]) -> None:
    """One vloc-runtime command in this process (its JSON summary on stdout is discarded: the files hold it)."""
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = runtime_main(arguments)
    if code != 0:
        raise SystemExit(f"vloc-runtime {' '.join(arguments)} failed with exit code {code}")


def build_map(model: Path, flight: Path, trajectory: str, lsr: float, out: Path, rebuild: bool) -> Path:
    if rebuild or not (out / "map.json").is_file():
        learning = flight / trajectory / "learning"
        run_runtime(["map-build", "--model", str(model), "--images", str(learning / "images"),
                     "--poses", str(learning / "poses.txt"), "--lsr", f"{lsr:g}", "--out", str(out), "--quiet"])  # fmt: skip
    return out


def localize(model: Path, flight: Path, trajectory: str, map_dir: Path, correction: str, csr: float, altitude: float,
             out: Path, extra: list[str]) -> dict:  # fmt: skip
    localization = flight / trajectory / "localization"
    arguments = ["localize", "--model", str(model), "--camera", str(flight / "camera.yaml"), "--map", str(map_dir),
                 "--images", str(localization / "images"), "--altitude-m", f"{altitude:g}",
                 "--truth", str(localization / "poses.txt"), "--correction", correction, "--csr", f"{csr:g}",
                 "--out", str(out), "--quiet", *extra]  # fmt: skip
    started = time.perf_counter()
    run_runtime(arguments)
    summary = json.loads((out / "summary.json").read_text())
    metrics = json.loads((out / "metrics.json").read_text())
    return {"summary": summary, "metrics": metrics, "wall_s": time.perf_counter() - started,
            "command": "vloc-runtime " + " ".join(arguments)}  # fmt: skip


def dataset_altitude(flight: Path) -> float:
    text = (flight / "dataset.yaml").read_text() if (flight / "dataset.yaml").is_file() else ""
    for line in text.splitlines():
        if line.startswith("altitude_m:"):
            return float(line.split(":", 1)[1])
    raise SystemExit(f"{flight}/dataset.yaml has no altitude_m; pass --altitude-m")


def _cm(value: float | None) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.2f}"


def table3(args: argparse.Namespace, models: dict[str, Path], altitude: float) -> tuple[str, list[dict]]:
    records, lines = [], []
    extra = ["--robust", args.robust]
    for trajectory in args.trajectories:
        runs = args.out / "runs"
        first_model = next(iter(models.values()))
        first_map = build_map(first_model, args.flight, trajectory, args.lsr,
                              args.out / "maps" / next(iter(models)) / f"{trajectory}_lsr{args.lsr:g}", args.rebuild)  # fmt: skip
        vo = localize(first_model, args.flight, trajectory, first_map, "none", args.csr, altitude,
                      runs / "vo" / trajectory, extra)  # fmt: skip
        vo_metrics = vo["metrics"]["vo"]
        for label, model in models.items():
            map_dir = build_map(model, args.flight, trajectory, args.lsr,
                                args.out / "maps" / label / f"{trajectory}_lsr{args.lsr:g}", args.rebuild)  # fmt: skip
            record = {
                "trajectory": trajectory, "model": label, "model_path": str(model), "lsr_m": args.lsr,
                "csr_m": args.csr, "path_length_m": vo_metrics["path_length_m"], "frames": vo_metrics["frames"],
                "vo_avg_drift_cm": vo_metrics["avg_drift_cm"], "vo_final_drift_cm": vo_metrics["final_drift_cm"],
                "vo_ate_rmse_m": vo_metrics["ate_rmse_m"], "vo_command": vo["command"],
            }  # fmt: skip
            for correction, (mode, options) in RUNS.items():
                run = localize(model, args.flight, trajectory, map_dir, mode, args.csr, altitude,
                               runs / label / trajectory / correction, extra + options)  # fmt: skip
                corrected, summary = run["metrics"]["corrected"], run["summary"]
                record.update({
                    f"{correction}_avg_drift_cm": corrected["avg_drift_cm"],
                    f"{correction}_final_drift_cm": corrected["final_drift_cm"],
                    f"{correction}_max_drift_cm": corrected["max_drift_cm"],
                    f"{correction}_ate_rmse_m": corrected["ate_rmse_m"],
                    f"{correction}_loops_accepted": summary["loops_accepted"],
                    f"{correction}_queries": summary["queries"],
                    f"{correction}_cpu_s": summary["cpu_s_total"],
                    f"{correction}_command": run["command"],
                })  # fmt: skip
            row = paper_row(label)
            record["paper_avg_drift_cm"] = PAPER_CM[row][trajectory] if row else None
            record["goal_cm"] = GOAL_FRACTION * PAPER_CM["yolov5"][trajectory]
            best = min(record["reset_avg_drift_cm"], record["graph_avg_drift_cm"])
            record["goal_met"] = {
                correction: bool(record[f"{correction}_avg_drift_cm"] <= record["goal_cm"]
                                 and record[f"{correction}_avg_drift_cm"] <= record["vo_avg_drift_cm"])
                for correction in CORRECTIONS
            }  # fmt: skip
            record["best_corrected_avg_drift_cm"] = best
            records.append(record)
            print(f"{trajectory} {label}: VO {record['vo_avg_drift_cm']:.2f} cm, reset {record['reset_avg_drift_cm']:.2f}, "
                  f"graph {record['graph_avg_drift_cm']:.2f}", file=sys.stderr)  # fmt: skip
    lines.append(f"Average drift in cm (mean Euclidean position error over the flight's frames, no alignment; "
                 f"final = at the last frame), LSR {args.lsr:g} m, CSR {args.csr:g} m, flight set `{args.flight}`.")  # fmt: skip
    lines.append("")
    lines.append("| flight | model | VO alone avg / final | reset avg / final | graph avg / final | loops reset | "
                 "loops graph | paper-rule reset avg / final (loops) | paper (Siamese) | goal <= | met (reset, graph) |")  # fmt: skip
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in records:
        met = ", ".join("yes" if r["goal_met"][c] else "no" for c in CORRECTIONS)
        lines.append(
            f"| {NAMES[r['trajectory']]} | {r['model']} | {_cm(r['vo_avg_drift_cm'])} / {_cm(r['vo_final_drift_cm'])} | "
            f"{_cm(r['reset_avg_drift_cm'])} / {_cm(r['reset_final_drift_cm'])} | "
            f"{_cm(r['graph_avg_drift_cm'])} / {_cm(r['graph_final_drift_cm'])} | "
            f"{r['reset_loops_accepted']}/{r['reset_queries']} | {r['graph_loops_accepted']}/{r['graph_queries']} | "
            f"{_cm(r['reset_paper_avg_drift_cm'])} / {_cm(r['reset_paper_final_drift_cm'])} "
            f"({r['reset_paper_loops_accepted']}/{r['reset_paper_queries']}) | "
            f"{_cm(r['paper_avg_drift_cm'])} | {_cm(r['goal_cm'])} | {met} |"
        )  # fmt: skip
    lines.append("")
    lines.append("reset / graph: each loop verified (ORB + RANSAC homography + planar PnP: a metric pose), candidates "
                 "within 3 m of the estimate. Paper-rule reset: seed 000's rule, snap to the best embedding match "
                 "under the model's threshold anywhere in the map, no verification. Goal (on reset and graph): "
                 "corrected drift <= half the paper's Siamese YOLOv5 figure and never above VO alone. Loops: "
                 "accepted / queried. VO alone does not depend on the model (one run per flight).")  # fmt: skip
    return "\n".join(lines) + "\n", records


def sweep(args: argparse.Namespace, models: dict[str, Path], altitude: float) -> list[dict]:
    label = args.sweep_model or next(iter(models))
    if label not in models:
        raise SystemExit(f"--sweep-model {label!r}: not one of the --model labels {', '.join(models)}")
    model = models[label]
    points = []
    for trajectory in args.sweep_trajectories:
        for lsr in args.sweep_lsr:
            map_dir = build_map(model, args.flight, trajectory, lsr, args.out / "maps" / label / f"{trajectory}_lsr{lsr:g}",
                                args.rebuild)  # fmt: skip
            for csr in args.sweep_csr:
                out = args.out / "runs" / "sweep" / label / trajectory / f"lsr{lsr:g}_csr{csr:g}_{args.sweep_correction}"
                run = localize(model, args.flight, trajectory, map_dir, args.sweep_correction, csr, altitude, out,
                               ["--robust", args.robust])  # fmt: skip
                summary, corrected = run["summary"], run["metrics"]["corrected"]
                length = corrected["path_length_m"]
                points.append({
                    "trajectory": trajectory, "model": label, "correction": args.sweep_correction, "lsr_m": lsr,
                    "csr_m": csr, "map_keyframes": summary["map_keyframes"], "avg_drift_cm": corrected["avg_drift_cm"],
                    "final_drift_cm": corrected["final_drift_cm"], "vo_avg_drift_cm": run["metrics"]["vo"]["avg_drift_cm"],
                    "network_calls": summary["network_calls"], "calls_per_m": summary["network_calls"] / length,
                    "loops_accepted": summary["loops_accepted"], "cpu_s": summary["cpu_s_total"],
                    "cpu_s_per_m": summary["cpu_s_total"] / length, "path_length_m": length, "command": run["command"],
                })  # fmt: skip
                print(f"sweep {trajectory} LSR {lsr:g} CSR {csr:g}: {corrected['avg_drift_cm']:.2f} cm, "
                      f"{summary['network_calls']} calls", file=sys.stderr)  # fmt: skip
    return points


def plot_sweep(points: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    trajectories = sorted({p["trajectory"] for p in points}, key=TRAJECTORIES.index)
    markers = dict(zip(TRAJECTORIES, ("o", "s", "^")))
    lsrs = sorted({p["lsr_m"] for p in points})
    colours = dict(zip(lsrs, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    for axis, key, xlabel in ((axes[0], "calls_per_m", "network calls per metre (1 / CSR)"),
                              (axes[1], "cpu_s_per_m", "CPU seconds per metre (VO + network + verification + graph)")):  # fmt: skip
        for trajectory in trajectories:
            for lsr in lsrs:
                line = sorted((p for p in points if p["trajectory"] == trajectory and p["lsr_m"] == lsr), key=lambda p: p[key])
                axis.plot([p[key] for p in line], [p["avg_drift_cm"] for p in line], marker=markers[trajectory],
                          color=colours[lsr], label=f"{trajectory}, LSR {lsr:g} m")  # fmt: skip
                for p in line:
                    axis.annotate(f"CSR {p['csr_m']:g}", (p[key], p["avg_drift_cm"]), fontsize=6, xytext=(3, 3),
                                  textcoords="offset points")  # fmt: skip
        axis.set_xlabel(xlabel)
        axis.set_ylabel("average drift [cm]")
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=130)
    plt.close(figure)
    atomic_write_bytes(path, buffer.getvalue())


def environment() -> dict:
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        sha = ""
    return {"git_sha": sha, "machine": platform.machine(), "processor": platform.processor(), "python": platform.python_version()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--flight", required=True, type=Path, help="flight set (vloc-data generate flight)")
    parser.add_argument("--model", required=True, action="append", help="LABEL=model.onnx (repeat); yolov5/resnet in "
                        "the label picks the paper's row")  # fmt: skip
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--trajectories", type=lambda t: t.split(","), default=list(TRAJECTORIES))
    parser.add_argument("--lsr", type=float, default=0.125)
    parser.add_argument("--csr", type=float, default=0.5)
    parser.add_argument("--altitude-m", type=float, help="default: the flight set's dataset.yaml altitude_m")
    parser.add_argument("--robust", default="cauchy", choices=("cauchy", "huber", "geman_mcclure", "none"))
    parser.add_argument("--no-sweep", action="store_true")
    parser.add_argument("--sweep-model", help="model label for the sweep (default: the first --model)")
    parser.add_argument("--sweep-trajectories", type=lambda t: t.split(","), default=list(TRAJECTORIES))
    parser.add_argument("--sweep-csr", type=floats, default=[0.5, 1.0, 2.0])
    parser.add_argument("--sweep-lsr", type=floats, default=[0.125, 0.25, 0.5])
    parser.add_argument("--sweep-correction", default="graph", choices=("reset", "graph"))
    parser.add_argument("--rebuild", action="store_true", help="rebuild maps that already exist under OUT/maps")
    args = parser.parse_args(argv)
    for trajectory in set(args.trajectories) | set(args.sweep_trajectories):
        if trajectory not in TRAJECTORIES:
            raise SystemExit(f"unknown trajectory {trajectory!r}; expected {', '.join(TRAJECTORIES)}")
        if not (args.flight / trajectory / "localization" / "images").is_dir():
            raise SystemExit(f"{args.flight}/{trajectory}: no localization pass (generate it with vloc-data generate flight)")
    models = parse_models(args.model)
    altitude = args.altitude_m if args.altitude_m is not None else dataset_altitude(args.flight)
    args.out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    text, records = table3(args, models, altitude)
    atomic_write_text(args.out / "table3.md", text)
    report = {"table": records, "flight": str(args.flight), "altitude_m": altitude, "environment": environment(),
              "command": " ".join([sys.executable, *sys.argv]), "wall_s": time.perf_counter() - started}  # fmt: skip
    atomic_write_text(args.out / "table3.json", json.dumps(report, indent=2) + "\n")
    print(text)
    if not args.no_sweep:
        points = sweep(args, models, altitude)
        atomic_write_text(args.out / "sweep.json", json.dumps({"points": points, "environment": environment()}, indent=2) + "\n")
        label = args.sweep_model or next(iter(models))
        plot_sweep(points, args.out / "sweep.png", f"CSR x LSR sweep, {label}, {args.sweep_correction}, `{args.flight.name}`")
        print(f"sweep: {len(points)} runs -> {args.out / 'sweep.png'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
