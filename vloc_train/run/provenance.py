"""Where a result came from: the git commit of the code and one hash of the run's resolved config.

A training run computes its hash once (``run_provenance``), from the config with every
``${...}`` resolved, and writes that config to ``<run>/.hydra/resolved.yaml``
(``RESOLVED_CONFIG``). The same value goes into ``metrics.json`` (``config_hash``), into the
checkpoints (``vloc_config``) and from them into the ONNX file's ``exported_from``, so
``config_hash(yaml.safe_load(resolved.yaml))`` recomputes it and an ONNX file leads to its
run's metrics.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import platform
import resource
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from omegaconf import DictConfig, OmegaConf
from vloc_runtime.formats import atomic_write_text

# Config sections that describe where a run is, not what it computes: excluded from the hash.
_NOT_HASHED = ("paths", "hydra", "ckpt_path", "experiment_name", "tags")
# Beside Hydra's .hydra/config.yaml, which keeps the ${...} interpolations unresolved.
RESOLVED_CONFIG = "resolved.yaml"
# What a checkpoint of a run older than the recorded hash says instead of a made-up value.
UNKNOWN = "unknown"


def git_sha(directory: str | Path | None = None) -> str:
    """HEAD's commit (with ``-dirty`` if tracked files changed), or "unknown" outside a git checkout."""
    where = Path(directory) if directory is not None else Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, check=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=where, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return UNKNOWN
    return f"{sha}-dirty" if dirty else sha


def config_hash(config: dict[str, Any]) -> str:
    """12 hex digits of sha256 over the config's canonical JSON, independent of where the run lives.

    Location keys are left out, and every value that holds one of the config's own ``paths``
    (the run folder, the checkout, the data folder: checkpoint dirs, logger dirs, dataset paths)
    has it replaced by ``<paths.NAME>``, so the same config run twice, in two folders or on two
    machines, hashes the same. A pure function of the resolved mapping: resolved.yaml recomputes it.
    """
    paths = config.get("paths") if isinstance(config.get("paths"), dict) else {}
    # Longest first: output_dir/checkpoints becomes <paths.checkpoint_dir>, not <paths.output_dir>/checkpoints.
    locations = sorted(((str(value), str(key)) for key, value in paths.items() if isinstance(value, str) and len(value) > 1),
                       key=lambda item: -len(item[0]))  # fmt: skip

    def placeholders(value: Any) -> Any:
        if isinstance(value, str):
            for text, key in locations:
                value = value.replace(text, f"<paths.{key}>")
            return value
        if isinstance(value, dict):
            return {key: placeholders(item) for key, item in value.items()}
        if isinstance(value, list | tuple):
            return [placeholders(item) for item in value]
        return value

    kept = {key: placeholders(value) for key, value in config.items() if key not in _NOT_HASHED}
    text = json.dumps(kept, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:12]


@dataclass(frozen=True)
class RunProvenance:
    """A run's resolved config, its hash and the code's commit, computed once at the start of the run."""

    resolved: dict[str, Any]
    config_hash: str
    git_sha: str
    # The hash with the seed (and everything interpolated from it) held at 0: runs of one
    # experiment that differ only in their seed share it, so tables can pool them.
    config_hash_without_seed: str


def run_provenance(cfg: DictConfig) -> RunProvenance:
    """Resolve ``cfg`` (every interpolation) and hash it; the one hash the run's files carry."""
    resolved = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(resolved, dict)
    seedless = copy.deepcopy(cfg)
    if "seed" in seedless:
        seedless.seed = 0
    return RunProvenance(
        resolved={str(key): value for key, value in resolved.items()}, config_hash=config_hash(resolved),  # type: ignore[arg-type]
        git_sha=git_sha(), config_hash_without_seed=config_hash(OmegaConf.to_container(seedless, resolve=True)),  # type: ignore[arg-type]
    )  # fmt: skip


def write_resolved_config(path: Path, provenance: RunProvenance) -> Path:
    """The resolved config as YAML (atomically), headed by its hash and commit as comments."""
    header = (
        "# The run's config with every interpolation resolved (Hydra's config.yaml beside it keeps them).\n"
        f"# config_hash: {provenance.config_hash}  (vloc_train.run.provenance.config_hash of this mapping)\n"
        f"# git_sha: {provenance.git_sha}\n"
    )
    body = yaml.safe_dump(provenance.resolved, sort_keys=False, default_flow_style=False, allow_unicode=True)
    atomic_write_text(path, header + body)
    return path


def read_resolved_config(path: Path) -> dict[str, Any]:
    """A resolved.yaml back as the mapping whose ``config_hash`` the run recorded."""
    loaded = yaml.safe_load(path.read_text())
    if not isinstance(loaded, dict):
        raise ValueError(f"{path}: not a YAML mapping")
    return loaded


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux); elsewhere what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict[str, Any]:
    """Where a run computed, as metrics.json's ``machine``: host, platform, CPU count and thread settings.

    ``torch_threads`` is what the run's floating-point sums were split over (it changes a long
    run's numbers, README "Train"); ``omp_num_threads`` is the environment variable as set (None unset).
    """
    import torch

    return {
        "host": platform.node(), "platform": platform.platform(), "python": platform.python_version(),
        "torch": torch.__version__, "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "cuda_device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }  # fmt: skip


def cpu_seconds() -> float:
    """CPU time (user + system) of this process and of its finished children (data-loader workers) so far."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime
