"""DataLoader workers start inside joblib's loky processes (the `hydra=joblib` sweep launcher)."""

from __future__ import annotations

import multiprocessing
import sys
from pathlib import Path

import joblib

from vloc_train.data.loaders import worker_context

TESTS = Path(__file__).resolve().parent


def _first_batches_in_a_loky_worker(root: str) -> tuple[str, int, int]:
    sys.path.insert(0, str(TESTS))
    from detection_toy import make_toy_yolo_dataset

    from vloc_train.data.detection_datamodule import DetectionDataModule

    data = make_toy_yolo_dataset(Path(root) / "toy", {"train": 4, "val": 2})
    datamodule = DetectionDataModule(str(data), imgsz=64, batch_size=2, num_workers=1, validate=False)
    datamodule.setup("fit")
    images, _, _ = next(iter(datamodule.train_dataloader()))
    plain = DetectionDataModule(str(data), imgsz=64, batch_size=2, num_workers=0, validate=False)
    plain.setup("fit")
    expected, _, _ = next(iter(plain.train_dataloader()))
    return multiprocessing.get_start_method(allow_none=True), int(images.shape[0]), int((images != expected).sum())


def test_detection_loader_workers_start_inside_a_loky_process(tmp_path):
    (method, batch, differing), = joblib.Parallel(n_jobs=2, backend="loky")(
        [joblib.delayed(_first_batches_in_a_loky_worker)(str(tmp_path))])
    assert method == "loky"  # the case that failed: torch's worker Process under loky's Popen
    assert batch == 2 and differing == 0


def test_standard_start_methods_are_left_alone():
    assert worker_context(0) is None
    if multiprocessing.get_start_method(allow_none=True) in (None, "fork", "spawn", "forkserver"):
        assert worker_context(2) is None


def test_a_foreign_start_method_gets_the_platform_one(monkeypatch):
    monkeypatch.setattr(multiprocessing, "get_start_method", lambda allow_none=False: "loky")
    context = worker_context(1)
    assert context is not None and context.get_start_method() in ("fork", "spawn")
    assert worker_context(0) is None  # no workers, nothing to start
