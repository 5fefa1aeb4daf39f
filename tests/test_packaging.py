"""A plain install works: both distributions without ``[dev]`` in a clean venv run a step of every family.

The venv is a fresh ``python -m venv`` (no system site packages), so every package the code
imports at run time must come from the declared dependencies: an undeclared one (PyYAML,
Pillow, the segmentation module's torchmetrics + pycocotools) fails here, not on a user's
machine. Then one ``debug=fdr`` step (one train, val and test batch) of the Siamese, detection
and multi-task segmentation families runs through the venv's ``vloc-train`` console script.

Installing torch (with its CUDA libraries, about 6 GB unpacked) takes 2-3 minutes and the
rest of the dependencies 3 more on a 2-core machine, above what the default CI run may spend,
so the test is marked ``install`` and runs only with ``VLOC_CI_INSTALL_TEST=1``
(``VLOC_CI_INSTALL_TEST=1 bash .ci/run``, or ``VLOC_CI_INSTALL_TEST=1 pytest -m install``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# One experiment per family, and the metric its metrics.json must carry after the step.
FAMILIES = [("quickstart", "test/auc_roc"), ("yolov8n_cpu", "test/map50"), ("yolov5s_psp_cpu", "test/miou")]
# Small batches and images keep one fdr step of each family to seconds on a CPU.
FAMILY_OVERRIDES = {
    "quickstart": ["export_onnx=false", "~after_run"],
    "yolov8n_cpu": ["data.imgsz=160", "data.batch_size=2", "data.eval_batch_size=2", "data.num_workers=0"],
    "yolov5s_psp_cpu": ["data.image_size=[128,160]", "data.batch_size=2", "data.eval_batch_size=2"],
}

pytestmark = [
    pytest.mark.slow,
    pytest.mark.install,
    pytest.mark.skipif(os.environ.get("VLOC_CI_INSTALL_TEST") != "1", reason="installs torch into a fresh venv (~6 min, 6 GB): set VLOC_CI_INSTALL_TEST=1"),
]


def _clean_env(venv: Path) -> dict[str, str]:
    env = {key: value for key, value in os.environ.items() if key not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["PATH"] = os.pathsep.join([str(venv / "bin"), env.get("PATH", "")])
    env["VIRTUAL_ENV"] = str(venv)
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def _run(command: list[str], env: dict[str, str], cwd: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    started = time.perf_counter()
    result = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    print(f"[{time.perf_counter() - started:.0f} s] {' '.join(command[:6])}{' ...' if len(command) > 6 else ''}")
    assert result.returncode == 0, f"{' '.join(command)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


@pytest.fixture
def venv(tmp_path: Path) -> Iterator[Path]:
    """A clean venv, removed afterwards (pytest keeps its last temp dirs, and this one holds 6 GB)."""
    folder = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(folder)], check=True, timeout=300)
    yield folder
    shutil.rmtree(folder, ignore_errors=True)


def test_plain_install_runs_one_fdr_step_of_each_family(venv: Path, tmp_path: Path) -> None:
    env = _clean_env(venv)
    python = str(venv / "bin" / "python")
    pip = [python, "-m", "pip", "--quiet", "--disable-pip-version-check"]
    # torch first and pinned, as the README installs it; --no-compile skips byte-compiling torch's
    # Python files at install time (a third of the install on 2 cores), they compile on import.
    _run([*pip, "install", "--no-compile", "torch==2.14.1", "torchvision==0.29.1"], env, tmp_path, timeout=1800)
    _run([*pip, "install", "--no-compile", "-e", str(REPO / "runtime"), "-e", str(REPO)], env, tmp_path, timeout=1800)
    # The environment is the declared dependencies and nothing of [dev].
    for dev_only in ("pytest", "ruff"):
        probe = subprocess.run([python, "-c", f"import {dev_only}"], env=env, capture_output=True, timeout=120)
        assert probe.returncode != 0, f"{dev_only} is installed without [dev]"
    _run([*pip, "check"], env, tmp_path, timeout=300)

    data_dir = tmp_path / "datasets"
    for experiment, metric in FAMILIES:
        run_dir = tmp_path / "runs" / experiment
        arguments = [f"experiment={experiment}", "debug=fdr", f"paths.data_dir={data_dir}", f"hydra.run.dir={run_dir}",
                     *FAMILY_OVERRIDES[experiment]]  # fmt: skip
        _run([str(venv / "bin" / "vloc-train"), *arguments], env, tmp_path, timeout=1200)
        metrics = json.loads((run_dir / "metrics.json").read_text())
        assert metrics["experiment"] == f"{experiment}_debug_fdr"
        assert isinstance(metrics.get(metric), float), f"{experiment}: no {metric} in {sorted(metrics)}"
