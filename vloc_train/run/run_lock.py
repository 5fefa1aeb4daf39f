"""One training run per run folder.

Hydra names a run folder after the second it started (``outputs/<task>/<experiment>/<date>_<time>``), so
two runs launched in the same second, e.g. two seeds started side by side from a shell loop, write into
one folder: checkpoints, ``csv/metrics.csv`` and ``metrics.json`` of one would overwrite the other's and
both would look complete. A run claims its folder with a lock file holding its process id; a second run
is refused while that process lives. A lock left by a run that died (its process is gone) is taken over,
so resuming into the folder of a crashed run works.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from vloc_runtime.subcommands import CommandError

LOCK_NAME = ".vloc_run.lock"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def _holder(lock: Path) -> int | None:
    try:
        return int(lock.read_text().strip() or 0) or None
    except (OSError, ValueError):
        return None


@contextmanager
def claim_run_dir(folder: Path) -> Iterator[None]:
    """Hold ``folder/.vloc_run.lock`` for the duration; refuse a folder another live run holds."""
    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / LOCK_NAME
    for _ in range(2):
        try:
            descriptor = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            holder = _holder(lock)
            if holder is not None and holder != os.getpid() and _alive(holder):
                raise CommandError(f"run folder {folder} is in use by another run (process {holder}, started in the same "
                                   f"second?); give this one its own folder with hydra.run.dir=...") from None
            lock.unlink(missing_ok=True)  # a dead run's lock
            continue
        with os.fdopen(descriptor, "w") as handle:
            handle.write(f"{os.getpid()}\n")
        break
    else:
        raise CommandError(f"could not claim run folder {folder}: {lock} keeps reappearing")
    try:
        yield
    finally:
        if _holder(lock) == os.getpid():
            lock.unlink(missing_ok=True)
