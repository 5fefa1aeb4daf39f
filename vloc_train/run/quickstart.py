"""The end of ``vloc-train experiment=quickstart``: the runtime loop query and a summary of where things are.

Training, testing and ONNX export are the normal spine (the experiment sets
``export_onnx: true``); this hook then renders a short synthetic flight if it is missing,
runs ``vloc-runtime loop`` with the exported model over its images, and prints the path
of every result.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

from vloc_runtime.subcommands import CommandError


def ensure_flight(flight_dir: Path, seed: int, size: str) -> Path:
    """The flight dataset at ``flight_dir`` (rendered with the synthetic world when absent)."""
    if not (flight_dir / "dataset.yaml").is_file():
        from vloc_train.data.synth import generate

        print(f"rendering a synthetic flight into {flight_dir} ...")
        generate("flight", flight_dir, seed=seed, size=size)
    return flight_dir


def flight_images(flight_dir: Path, trajectory: str | None, flight_pass: str) -> Path:
    trajectories = sorted(path.parent.parent for path in flight_dir.glob(f"*/{flight_pass}/images"))
    if trajectory is not None:
        trajectories = [path for path in trajectories if path.name == trajectory]
    if not trajectories:
        raise CommandError(f"{flight_dir}: no <trajectory>/{flight_pass}/images folder" + (f" for {trajectory!r}" if trajectory else ""))
    return trajectories[0] / flight_pass / "images"


def loop_demo(run_dir: str, metrics: dict[str, Any], flight_dir: str, trajectory: str | None = None,
              flight_pass: str = "localization", database_pass: str = "learning", seed: int = 0, size: str = "small") -> Path:  # fmt: skip
    """Match a flight's ``flight_pass`` frames against its ``database_pass`` keyframes with the exported model."""
    from vloc_runtime.cli import main as runtime_main

    if "onnx" not in metrics:
        raise CommandError("quickstart: no ONNX file was exported (export_onnx must be true and a best checkpoint exist)")
    run = Path(run_dir)
    flight = ensure_flight(Path(flight_dir), seed, size)
    queries = flight_images(flight, trajectory, flight_pass)
    database = queries.parent.parent / database_pass / "images"
    loops_csv = run / "loops.csv"
    arguments = ["loop", "--model", str(metrics["onnx"]), "--images", str(queries), "--out", str(loops_csv)]
    if database.is_dir():
        arguments += ["--database", str(database)]
    exit_code = runtime_main(arguments)
    if exit_code != 0:
        raise CommandError(f"quickstart: vloc-runtime loop failed (exit {exit_code})")
    with loops_csv.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    loops = sum(1 for row in rows if str(row.get("loop", "")).lower() in ("1", "true"))
    print()
    print("quickstart results")
    print(f"  run directory      {run}")
    print(f"  metrics            {run / 'metrics.json'}  (val ROC AUC {metrics.get('val/auc_roc', float('nan')):.4f}, "
          f"test ROC AUC {metrics.get('test/auc_roc', float('nan')):.4f})")  # fmt: skip
    print(f"  plots              {run / 'plots'}")
    print(f"  checkpoints        {run / 'checkpoints'}")
    print(f"  tensorboard        tensorboard --logdir {run / 'tensorboard'}")
    print(f"  ONNX model         {metrics['onnx']}")
    print(f"  loop queries       {loops_csv}  ({len(rows)} frames of {queries}, {loops} loop decisions)")
    return loops_csv
