"""Finding what a report can show under the folders it is given: training runs and the system tables' outputs.

A training run is a folder whose ``metrics.json`` names its ``experiment`` and ``task`` (what
``vloc-train`` writes). Its provenance is read from the files the run left, never guessed:
the command from ``.hydra/hydra.yaml`` (the job's overrides), the config hash and git commit
from ``metrics.json`` (checked against ``.hydra/resolved.yaml`` when that is there), the
machine, thread count and CPU time from ``metrics.json`` (runs recorded before those keys
existed say "not recorded"; the host then comes from the TensorBoard event file's name, which
TensorBoard builds from the host name).

The system tables are recognised by the files their scripts write: ``table3.json``
(scripts/table3_localization.py), ``object_loops.json`` (scripts/object_loop_table.py), a
``table.json`` with per-axis errors (scripts/positioning_table.py) and a ``metrics.json`` with
``label_accuracy`` beside ``report.md`` (scripts/eval_semantic_map.py).
"""

from __future__ import annotations

import json
import shlex
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from vloc_train.run import provenance

NOT_RECORDED = "not recorded"
# System table kind -> (file the script writes, what identifies it inside the JSON).
SYSTEM_KINDS = ("localization", "object_loops", "positioning", "semantic_map")


class ReportInputError(ValueError):
    """A path given to the report that does not exist or holds nothing the report can show."""


@dataclass(frozen=True)
class RunProvenance:
    """Where one run's numbers came from, each field as the run recorded it (or ``NOT_RECORDED``)."""

    command: str
    config_hash: str
    config_hash_checked: bool | None  # True: resolved.yaml recomputes it; False: it does not; None: no resolved.yaml
    git_sha: str
    host: str
    threads: str
    cpu_s: float | None
    duration_s: float | None


@dataclass(frozen=True)
class TrainingRun:
    directory: Path
    metrics: dict[str, Any]
    provenance: RunProvenance

    @property
    def experiment(self) -> str:
        return str(self.metrics.get("experiment", ""))

    @property
    def seed(self) -> Any:
        return self.metrics.get("seed")


@dataclass
class Found:
    """Everything under the report's inputs."""

    runs: list[TrainingRun] = field(default_factory=list)
    systems: dict[str, list[Path]] = field(default_factory=lambda: {kind: [] for kind in SYSTEM_KINDS})
    bench_files: list[Path] = field(default_factory=list)
    evaluations: list[Path] = field(default_factory=list)  # vloc-eval folders: listed, never table rows

    def run_by_file(self) -> dict[str, TrainingRun]:
        return {str(run.directory / "metrics.json"): run for run in self.runs}


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ReportInputError(f"{path}: not valid JSON ({error})") from None


def _is_training_metrics(data: Any) -> bool:
    # vloc-eval writes experiment and task too, with the evaluated ``checkpoint``: a re-evaluation, not a run.
    return isinstance(data, dict) and "experiment" in data and "task" in data and "checkpoint" not in data


def _is_evaluation(data: Any) -> bool:
    return isinstance(data, dict) and "task" in data and "checkpoint" in data


def _system_kind(path: Path, data: Any) -> str | None:
    if not isinstance(data, dict):
        return None
    if path.name == "table3.json" and "table" in data:
        return "localization"
    if path.name == "object_loops.json" and "rows" in data:
        return "object_loops"
    if path.name == "table.json" and isinstance(data.get("rows"), dict) and all(
        isinstance(row, dict) and "err_3d_cm" in row for row in data["rows"].values()
    ):
        return "positioning"
    if path.name == "metrics.json" and "label_accuracy" in data and (path.parent / "report.md").is_file():
        return "semantic_map"
    return None


def collect(paths: Sequence[Path]) -> Found:
    """Every training run, system-table output and vloc-bench file under ``paths`` (folders or files).

    A file under two of the paths counts once. Raises ``ReportInputError`` for a path that does not
    exist or under which there is nothing to report.
    """
    found = Found()
    recognised: dict[Path, bool] = {}  # resolved file -> whether it is something the report shows
    for path in paths:
        if not path.exists():
            raise ReportInputError(f"{path}: no such file or folder")
        candidates = [path] if path.is_file() else sorted(
            [*path.rglob("metrics.json"), *path.rglob("table3.json"), *path.rglob("object_loops.json"),
             *path.rglob("table.json"), *path.rglob("bench.json")])  # fmt: skip
        holds_something = False
        for file in candidates:
            resolved = file.resolve()
            if resolved not in recognised:
                recognised[resolved] = _add(found, file)
            holds_something = holds_something or recognised[resolved]
        if not holds_something:
            raise ReportInputError(
                f"{path}: holds no runs (no metrics.json of a vloc-train run, and no table3.json, object_loops.json, "
                "positioning table.json, semantic-map metrics.json or bench.json)"
            )
    return found


def _add(found: Found, file: Path) -> bool:
    """Put ``file`` where it belongs in ``found``; False when it is none of the files the report shows."""
    if file.name not in ("metrics.json", "table3.json", "object_loops.json", "table.json", "bench.json"):
        return False
    data = _read_json(file)
    if file.name == "bench.json":
        if isinstance(data, dict) and isinstance(data.get("rows"), list):
            found.bench_files.append(file)
            return True
        return False
    if file.name == "metrics.json" and _is_training_metrics(data):
        found.runs.append(TrainingRun(file.parent, data, run_provenance(file.parent, data)))
        return True
    if file.name == "metrics.json" and _is_evaluation(data):
        found.evaluations.append(file.parent)
        return True
    kind = _system_kind(file, data)
    if kind is not None:
        found.systems[kind].append(file.parent)
        return True
    return False


def _hydra_command(directory: Path) -> str | None:
    hydra_file = directory / ".hydra" / "hydra.yaml"
    overrides_file = directory / ".hydra" / "overrides.yaml"
    name, overrides = "train", None
    if hydra_file.is_file():
        try:
            hydra = (yaml.safe_load(hydra_file.read_text()) or {}).get("hydra", {})
        except yaml.YAMLError:
            hydra = {}
        name = str((hydra.get("job") or {}).get("name") or name)
        overrides = (hydra.get("overrides") or {}).get("task")
    if overrides is None and overrides_file.is_file():
        try:
            overrides = yaml.safe_load(overrides_file.read_text())
        except yaml.YAMLError:
            overrides = None
    if overrides is None:
        return None
    return " ".join([f"vloc-{name}", *(shlex.quote(str(item)) for item in overrides)])


def _host_from_tensorboard(directory: Path) -> str | None:
    # events.out.tfevents.<time>.<host>.<pid>.<n>: TensorBoard's own naming.
    for event in sorted((directory / "tensorboard").glob("events.out.tfevents.*")):
        parts = event.name.split(".")
        if len(parts) >= 7:
            return ".".join(parts[4:-2])
    return None


def _checked_hash(directory: Path, recorded: Any) -> bool | None:
    resolved = directory / ".hydra" / provenance.RESOLVED_CONFIG
    if not resolved.is_file() or not isinstance(recorded, str):
        return None
    try:
        return provenance.config_hash(provenance.read_resolved_config(resolved)) == recorded
    except (ValueError, yaml.YAMLError):
        return False


def _float(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def run_provenance(directory: Path, metrics: dict[str, Any]) -> RunProvenance:
    """The provenance fields of one run folder (see the module docstring for where each comes from)."""
    machine = metrics.get("machine") if isinstance(metrics.get("machine"), dict) else {}
    host = machine.get("host")
    if not host:
        from_events = _host_from_tensorboard(directory)
        host = f"{from_events} (from the TensorBoard file name)" if from_events else NOT_RECORDED
    if "torch_threads" in machine:
        omp = machine.get("omp_num_threads")
        threads = f"{machine['torch_threads']} (OMP_NUM_THREADS={'unset' if omp is None else omp}, {machine.get('cpu_count')} CPUs)"
    else:
        threads = NOT_RECORDED
    return RunProvenance(
        command=_hydra_command(directory) or NOT_RECORDED,
        config_hash=str(metrics.get("config_hash") or NOT_RECORDED),
        config_hash_checked=_checked_hash(directory, metrics.get("config_hash")),
        git_sha=str(metrics.get("git_sha") or NOT_RECORDED),
        host=str(host),
        threads=threads,
        cpu_s=_float(metrics.get("cpu_s")),
        duration_s=_float(metrics.get("duration_s")),
    )


def newest(paths: Iterable[Path], name: str) -> Path | None:
    """The folder among ``paths`` whose ``name`` file is newest (the latest run of a system table)."""
    existing = [path for path in paths if (path / name).is_file()]
    return max(existing, key=lambda path: (path / name).stat().st_mtime) if existing else None
