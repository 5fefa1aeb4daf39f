"""scripts/object_loop_table.py's val choices: the per-class F1 confidences against a hand computation."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from vloc_runtime.object_loop import FrameObjects
from vloc_runtime.semantic_library import SemanticLibrary

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import object_loop_table  # noqa: E402

LIBRARY = SemanticLibrary("lib", ("kiosk", "tree"), ("person",), 0.5)


def test_per_class_f1_thresholds_by_hand():
    # frame 1: two kiosks labelled; detections 0.9 (hit), 0.6 (miss: elsewhere), 0.3 (hit on the second kiosk)
    labels = [FrameObjects(np.array([[0, 0, 10, 10], [50, 50, 60, 60]], float), ("kiosk", "kiosk"), np.ones(2)),
              FrameObjects(np.array([[0, 0, 10, 10]], float), ("tree",), np.ones(1))]
    found = [FrameObjects(np.array([[0, 0, 10, 10], [20, 20, 30, 30], [50, 50, 60, 61]], float),
                          ("kiosk", "kiosk", "kiosk"), np.array([0.9, 0.6, 0.3])),
             FrameObjects(np.zeros((0, 4)), (), np.zeros(0))]
    chosen = object_loop_table._class_f1_thresholds(found, labels, LIBRARY)
    # kiosk: t <= 0.3 -> 2 hits of 3 detections, 2 labels: F1 = 4/5; 0.3 < t <= 0.6 -> 1 of 2: 2/4;
    # 0.6 < t <= 0.9 -> 1 of 1: 2/3. Best 0.8 at the highest grid threshold <= 0.3.
    assert chosen["kiosk"] == (pytest.approx(0.3), pytest.approx(0.8))
    assert chosen["tree"][1] == 0.0  # never detected: F1 0, the class would be dropped
