"""Run the vloc CLIs in a subprocess against the tiny fixtures (tests/spine_fixtures.py)."""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
TINY = ["+model._target_=spine_fixtures.TinyModule", "+data._target_=spine_fixtures.RandomImages"]


def cli_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(TESTS), env.get("PYTHONPATH", "")]))
    env.setdefault("OMP_NUM_THREADS", "1")
    env.pop("HYDRA_FULL_ERROR", None)
    return env


def cli(command: str, *arguments: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """``python -m vloc_train.cli.<command>`` (the console scripts' code) with the fixtures importable."""
    module = {"vloc-runtime": "vloc_runtime.cli"}.get(command, f"vloc_train.cli.{command.removeprefix('vloc-')}")
    return subprocess.run([sys.executable, "-m", module, *arguments], cwd=cwd, env=cli_env(), capture_output=True, text=True, timeout=timeout)


def popen(command: str, *arguments: str, cwd: Path) -> subprocess.Popen[str]:
    module = f"vloc_train.cli.{command.removeprefix('vloc-')}"
    return subprocess.Popen([sys.executable, "-m", module, *arguments], cwd=cwd, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def inprocess(main: Callable[[list[str]], int], arguments: list[str], cwd: Path) -> tuple[int, str, str]:
    """Call a CLI's ``main(argv)`` in this process (no interpreter start-up): (exit code, stdout, stderr)."""
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    stdout, stderr = io.StringIO(), io.StringIO()
    previous_dir, previous_argv = Path.cwd(), list(sys.argv)
    if str(TESTS) not in sys.path:
        sys.path.insert(0, str(TESTS))
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            try:
                code = main(arguments)
            except SystemExit as exit_:
                code = exit_.code if isinstance(exit_.code, int) else 1
    finally:
        os.chdir(previous_dir)
        sys.argv = previous_argv
        GlobalHydra.instance().clear()
    return int(code or 0), stdout.getvalue(), stderr.getvalue()
