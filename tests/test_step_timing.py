"""StepTimer: per-phase wall times of real training steps that add up to the step, and the profiler's figures."""

from __future__ import annotations

import json

import lightning as L
import pytest
from detection_toy import make_toy_yolo_dataset

from vloc_train.data.detection_datamodule import DetectionDataModule
from vloc_train.lit.callbacks import EMA
from vloc_train.lit.detect import DetectionModule
from vloc_train.lit.step_timing import PHASES, TILING, StepTimer


@pytest.fixture()
def fitted(tmp_path):
    yaml = make_toy_yolo_dataset(tmp_path / "toy", {"train": 8, "val": 2})
    datamodule = DetectionDataModule(str(yaml), imgsz=64, batch_size=2, num_workers=0, close_mosaic=0, validate=False)
    module = DetectionModule(num_classes=3, imgsz=64, structure="trim", head="gdetect")
    ema = EMA(decay=0.9, warmup_steps=2)
    timer = StepTimer(out=str(tmp_path / "times.json"), warmup_steps=1, profile_start=2, profile_steps=2, top_ops=5)
    trainer = L.Trainer(max_epochs=2, accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0, callbacks=[ema, timer])  # fmt: skip
    trainer.fit(module, datamodule=datamodule)
    return json.loads((tmp_path / "times.json").read_text()), module


def test_phases_tile_every_step_and_the_hooks_are_removed(fitted):
    report, module = fitted
    steps = report["steps"]
    assert len(steps) == 8 and [step["global_step"] for step in steps] == list(range(8))
    for step in steps:
        assert set(PHASES) <= set(step)
        # every measured phase happened and they tile the step (other = the rest, never negative)
        for phase in ("forward", "loss", "assigner", "backward", "clip", "optimiser", "ema"):
            assert step[phase] > 0, (phase, step)
        assert step["other"] >= -0.01 and step["assigner"] < step["loss"]
        assert sum(step[phase] for phase in TILING) == pytest.approx(step["step"], abs=0.01)
    assert report["timed_steps"] == 5  # 8 steps, minus 1 warmup, minus 2 profiled
    assert report["images_per_s"] > 0 and [epoch["images"] for epoch in report["epochs"]] == [8, 8]
    assert report["phases"]["step"]["median_ms"] > 0
    # what the steps ran under: the module drops the NaN fill of new tensors while it trains
    assert report["torch_threads"] >= 1 and report["fill_uninitialized_memory"] is False
    # the module is left as it was: no hooks on the criterion, no wrapper on its methods
    assert not module.criterion._forward_hooks and not module.criterion._forward_pre_hooks
    assert "configure_gradient_clipping" not in vars(module)


def test_profiled_steps_report_aten_calls_and_phases(fitted):
    profiler = fitted[0]["profiler"]
    assert profiler["steps"] == 2 and profiler["aten_calls_per_step"] > 100
    assert {"forward", "loss", "backward", "optimiser", "ema"} <= set(profiler["phase_cpu_ms_per_step"])
    assert len(profiler["top_ops_by_self_cpu"]) == 5
