"""scripts/bench_train_vs_reference.py without a reference: vloc timed alone, and the A/B variant beside it."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from detection_toy import make_toy_yolo_dataset

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import bench_train_vs_reference  # noqa: E402


# Two real vloc-train runs of 2 epochs on 8 tiny images (about half a minute each).
@pytest.mark.slow
def test_variant_runs_beside_vloc_and_the_reference_is_skipped(tmp_path, capsys):
    data = make_toy_yolo_dataset(tmp_path / "toy", {"train": 8, "val": 2})
    out = tmp_path / "bench.json"
    assert bench_train_vs_reference.main([
        "--reference-python", str(tmp_path / "no_python"), "--data", str(data), "--imgsz", "64", "--batch", "4",
        "--threads", "1", "--workers", "1", "--epochs", "2", "--rounds", "1", "--variant", "data.worker_nice=5",
        "--out", str(out), "model.num_classes=3"]) == 0  # fmt: skip
    assert "reference skipped" in capsys.readouterr().err
    report = json.loads(out.read_text())
    assert report["reference"]["skipped"] and report["ratio_of_medians"] is None
    assert report["settings"]["variant_overrides"] == ["data.worker_nice=5"]
    (row,) = report["rounds"]
    assert row["order"] == ["vloc", "variant"]
    assert row["variant"]["command"].endswith("model.num_classes=3 data.worker_nice=5") and "worker_nice" not in row["vloc"]["command"]
    assert report["variant_over_vloc"] == pytest.approx(row["variant"]["images_per_s"] / row["vloc"]["images_per_s"], abs=1e-3)


def test_the_reference_note_is_the_version_line_not_the_first_import_banner(tmp_path):
    """ultralytics prints a settings banner on its first import, before the version the probe prints."""
    fake = tmp_path / "python"
    fake.write_text("#!/bin/sh\necho 'Creating new Ultralytics Settings v0.0.8 file'\necho 'View Ultralytics Settings ...'\necho 8.4.190\n")
    fake.chmod(0o755)
    assert bench_train_vs_reference.reference_available(str(fake)) == (True, "ultralytics 8.4.190")
    broken = tmp_path / "broken"
    broken.write_text("#!/bin/sh\necho 'ModuleNotFoundError: No module named ultralytics' >&2\nexit 1\n")
    broken.chmod(0o755)
    available, note = bench_train_vs_reference.reference_available(str(broken))
    assert not available and "cannot import ultralytics: ModuleNotFoundError" in note
    assert bench_train_vs_reference.reference_available(str(tmp_path / "missing"))[0] is False
