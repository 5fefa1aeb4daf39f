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


def _table_json(folder: Path, recalls: list[float], split: str = "test") -> Path:
    import json

    rows = [{"boxes": "detector", "dynamic": "with", "lighting": lighting, "method": "siamese", "queries": 20,
             "positives": 20, "precision": 1.0, "recall": 0.1, "max_recall_at_full_precision": recall, "pr_auc": 0.5}
            for lighting, recall in zip(("same", "changed"), recalls)]
    folder.mkdir()
    (folder / "object_loops.json").write_text(json.dumps({"split": split, "dataset": "d", "detector": f"{folder.name}.onnx",
                                                          "siamese": "s.onnx", "rows": rows}))
    return folder


def test_seed_table_is_the_mean_and_sample_std_of_the_runs(tmp_path):
    import object_loop_seeds

    runs = [_table_json(tmp_path / f"s{i}", [0.5 + 0.05 * i, 0.3 * i]) for i in range(3)]
    assert object_loop_seeds.main([*map(str, runs), "--out", str(tmp_path / "t.md")]) == 0
    text = (tmp_path / "t.md").read_text()
    changed = [0.0, 0.3, 0.6]
    assert f"| detector | with | changed | siamese | 1.000 ± 0.000 | 0.100 ± 0.000 | {np.mean(changed):.3f} ± {np.std(changed, ddof=1):.3f} |" in text
    assert "| detector | with | same | siamese | 1.000 ± 0.000 | 0.100 ± 0.000 | 0.550 ± 0.050 | 0.500 ± 0.000 | 20/20 |" in text
    # another split, or a run with a row the others lack, is refused
    other = _table_json(tmp_path / "other", [0.5, 0.5], split="val")
    with pytest.raises(SystemExit, match="other.*scores d:val"):
        object_loop_seeds.main([str(runs[0]), str(other), "--out", str(tmp_path / "u.md")])
    short = _table_json(tmp_path / "short", [0.5])
    with pytest.raises(SystemExit, match="differ in their rows, e.g. detector / with / changed / siamese"):
        object_loop_seeds.main([str(runs[0]), str(short), "--out", str(tmp_path / "u.md")])
