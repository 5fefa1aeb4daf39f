"""Every test runs with one torch thread, whichever tests are selected and in whatever order.

Numbers that come out of a few training steps depend on the thread count (the order of float sums),
and a module-level ``torch.set_num_threads`` applies to every test once the module is imported, so
the suite pins the count here instead. CI sets OMP_NUM_THREADS=1 as well; subprocesses inherit it.
"""

from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(autouse=True)
def one_torch_thread():
    torch.set_num_threads(1)
    yield
