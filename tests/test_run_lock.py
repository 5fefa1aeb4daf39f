"""One training run per run folder: a folder held by a live run is refused, a dead run's lock is taken over."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from spine_run import TINY, inprocess
from test_cli_errors import error_line
from vloc_runtime.subcommands import CommandError

from vloc_train.cli import train as train_cli
from vloc_train.run.run_lock import LOCK_NAME, claim_run_dir


def _live_process() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])


def test_a_folder_held_by_a_live_run_is_refused(tmp_path: Path) -> None:
    other = _live_process()
    try:
        (tmp_path / LOCK_NAME).write_text(f"{other.pid}\n")
        with pytest.raises(CommandError, match=f"in use by another run \\(process {other.pid}"):
            with claim_run_dir(tmp_path):
                pass
        assert (tmp_path / LOCK_NAME).read_text().strip() == str(other.pid)  # the other run keeps its lock
    finally:
        other.kill()
        other.wait()


def test_a_dead_runs_lock_is_taken_over_and_released(tmp_path: Path) -> None:
    finished = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (tmp_path / LOCK_NAME).write_text(finished.stdout)
    with claim_run_dir(tmp_path):
        assert (tmp_path / LOCK_NAME).read_text().strip() == str(os.getpid())
    assert not (tmp_path / LOCK_NAME).exists()


def test_vloc_train_refuses_a_run_folder_in_use(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    other = _live_process()
    try:
        (run_dir / LOCK_NAME).write_text(f"{other.pid}\n")
        line = error_line(*inprocess(train_cli.main, [*TINY, "trainer.max_epochs=1", f"hydra.run.dir={run_dir}"], tmp_path)[::2])
    finally:
        other.kill()
        other.wait()
    assert f"run folder {run_dir} is in use by another run" in line and "hydra.run.dir" in line
    assert not (run_dir / "metrics.json").exists()
    # once the other run is gone, the folder is the next run's, and a finished run leaves no lock behind
    code, _, stderr = inprocess(train_cli.main, [*TINY, "trainer.max_epochs=1", f"hydra.run.dir={run_dir}"], tmp_path)
    assert code == 0, stderr[-2000:]
    assert (run_dir / "metrics.json").is_file() and not (run_dir / LOCK_NAME).exists()
