"""What every datamodule's DataLoader shares: the multiprocessing context its workers start from.

A sweep run with ``hydra=joblib`` trains inside joblib's loky worker processes, whose default start
method is ``loky``; a DataLoader worker cannot be started that way (``'Process' object has no attribute
'env'``), so a detection sweep with ``data.num_workers > 0`` failed before its first batch. The loaders
then use the platform's own method instead ("fork" where it exists, as a plain run on Linux does).
"""

from __future__ import annotations

import multiprocessing
from multiprocessing.context import BaseContext

STANDARD_START_METHODS = (None, "fork", "spawn", "forkserver")


def worker_context(num_workers: int) -> BaseContext | None:
    """``multiprocessing_context`` for a DataLoader: None (the process's default) unless workers would be
    started by a method DataLoader workers cannot use."""
    if num_workers <= 0 or multiprocessing.get_start_method(allow_none=True) in STANDARD_START_METHODS:
        return None
    return multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn")
