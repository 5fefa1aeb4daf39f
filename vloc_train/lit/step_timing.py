"""``StepTimer``: where a training step's wall time goes, measured inside the real ``vloc-train`` loop.

Add it to any run without touching the experiment (the benchmarks and
``scripts/profile_train_step.py`` do)::

    vloc-train experiment=yolov8n_cpu +callbacks.step_timer._target_=vloc_train.lit.step_timing.StepTimer \\
        +callbacks.step_timer.out=step_times.json

Per training step it records, in milliseconds of wall time:

- ``data``: from the end of the previous step (or the epoch start) to ``on_train_batch_start``:
  waiting for the loader, plus the batch transfer hooks;
- ``forward``: from there to the loss module's call (layout / dtype conversion, the network);
- ``loss`` (the criterion's call) and, inside it, ``assigner`` (its ``assigner`` sub-module, when it has one);
- ``backward``: ``on_before_backward`` -> ``on_after_backward``;
- ``clip``: the module's ``configure_gradient_clipping`` call;
- ``optimiser``: from the end of clipping to the optimiser's step post-hook (Lightning calls
  ``optimizer.step(closure)``; the closure, forward to clipping, runs first inside it);
- ``ema``: the :class:`vloc_train.lit.callbacks.EMA` callback's per-batch update, when present;
- ``other``: the rest of the step (logging, zero_grad, Lightning's bookkeeping, other callbacks);
- ``step``: the whole step, ``data`` included.

With ``profile_steps > 0`` the ``profile_steps`` steps after ``profile_start`` also run under
``torch.profiler`` (each phase a ``record_function`` range); those steps are left out of the wall
statistics and the profiler's per-step figures (aten calls, ``aten::fill_`` calls, the most
expensive operators, each phase's profiled CPU time) go into the JSON as ``profiler``.

The JSON (written atomically at the end of fitting) holds every step's phases, the medians and
means over the timed steps (those after ``warmup_steps``), and per training epoch the images and
the seconds from ``on_train_epoch_start`` to the epoch's last step (validation excluded).
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path
from typing import Any

import lightning as L
import torch
from vloc_runtime.formats import atomic_write_text

PHASES = ("data", "forward", "loss", "assigner", "backward", "clip", "optimiser", "ema", "other", "step")
# The phases that tile a step (assigner is inside loss; step is their sum).
TILING = ("data", "forward", "loss", "backward", "clip", "optimiser", "ema", "other")


def _batch_size(batch: Any) -> int:
    first = batch[0] if isinstance(batch, list | tuple) else batch
    return int(first.shape[0]) if hasattr(first, "shape") else 0


def summarise(steps: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Median and mean (ms) of each phase over ``steps``."""
    if not steps:
        return {}
    return {phase: {"median_ms": round(statistics.median(s[phase] for s in steps), 3), "mean_ms": round(statistics.fmean(s[phase] for s in steps), 3)}
            for phase in PHASES}  # fmt: skip


class StepTimer(L.Callback):
    """Per-phase wall times of each training step (see the module docstring), written to ``out`` as JSON.

    Args:
        out: the JSON file (None: kept in :attr:`report` only).
        warmup_steps: steps left out of the statistics (worker start-up, allocator warm-up).
        profile_start / profile_steps: run ``profile_steps`` steps from global step ``profile_start``
            under ``torch.profiler``; 0 profiles nothing.
        top_ops: how many operators (by self CPU time) the profiler section lists.
    """

    def __init__(self, out: str | None = None, warmup_steps: int = 5, profile_start: int = 0, profile_steps: int = 0, top_ops: int = 20):
        self.out = Path(out) if out else None
        self.warmup_steps, self.profile_start, self.profile_steps, self.top_ops = int(warmup_steps), int(profile_start), int(profile_steps), int(top_ops)
        self.steps: list[dict[str, float]] = []
        self.epochs: list[dict[str, float]] = []
        self.report: dict[str, Any] = {}
        self._marks: dict[str, float] = {}
        self._durations: dict[str, float] = {}
        self._previous_end: float | None = None
        self._epoch: dict[str, float] | None = None
        self._step_index = 0
        self._profiler: torch.profiler.profile | None = None
        self._profiled: set[int] = set()
        self._range: Any = None
        self._handles: list[Any] = []
        self._wrapped: list[tuple[Any, str]] = []
        self.flags: dict[str, Any] = {}

    # ------------------------------------------------------------------ instrumentation
    def _now(self) -> float:
        return time.perf_counter()

    def _begin_range(self, name: str) -> None:
        if self._profiler is not None:
            self._end_range()
            self._range = torch.autograd.profiler.record_function(f"phase::{name}")
            self._range.__enter__()

    def _end_range(self) -> None:
        if self._range is not None:
            self._range.__exit__(None, None, None)
            self._range = None

    def _add(self, phase: str, started: float, ended: float) -> None:
        self._durations[phase] = self._durations.get(phase, 0.0) + (ended - started)

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if stage != "fit" or self._handles:
            return
        criterion = getattr(pl_module, "criterion", None)
        if isinstance(criterion, torch.nn.Module):
            self._time_module(pl_module, criterion, "loss")
            assigner = getattr(criterion, "assigner", None)
            if isinstance(assigner, torch.nn.Module):
                self._time_module(pl_module, assigner, "assigner")
        from vloc_train.lit.callbacks import EMA

        for callback in trainer.callbacks:
            if isinstance(callback, EMA):
                self._time_method(callback, "on_train_batch_end", "ema")

    def _time_module(self, pl_module: L.LightningModule, module: torch.nn.Module, phase: str) -> None:
        def before(_module, _inputs):
            if pl_module.training and "start" in self._marks:
                if phase == "loss":
                    self._add("forward", self._marks["start"], self._now())
                    self._begin_range("loss")
                self._marks[phase] = self._now()

        def after(_module, _inputs, _output):
            if pl_module.training and phase in self._marks:
                self._add(phase, self._marks.pop(phase), self._now())
                if phase == "loss":
                    self._end_range()

        self._handles += [module.register_forward_pre_hook(before), module.register_forward_hook(after)]

    def _time_method(self, owner: Any, name: str, phase: str, then: str | None = None) -> None:
        """Time ``owner.name`` calls as ``phase``; with ``then``, that phase starts when the call returns."""
        original = getattr(owner, name)

        def timed(*args, **kwargs):
            self._begin_range(phase)
            started = self._now()
            try:
                return original(*args, **kwargs)
            finally:
                ended = self._now()
                self._add(phase, started, ended)
                self._end_range()
                if then is not None:
                    self._begin_range(then)
                    self._marks[then] = ended

        setattr(owner, name, timed)
        self._wrapped.append((owner, name))

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # Lightning runs the closure (forward, loss, backward, clipping) inside optimizer.step, so
        # the step's own work starts where clipping ends and ends at the optimiser's post-hook.
        self._time_method(pl_module, "configure_gradient_clipping", "clip", then="optimiser")
        for optimizer in trainer.optimizers:
            self._handles.append(optimizer.register_step_post_hook(self._optimiser_post))

    def _optimiser_post(self, _optimizer, _args, _kwargs) -> None:
        if "optimiser" in self._marks:
            self._add("optimiser", self._marks.pop("optimiser"), self._now())
        self._end_range()

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # After every setup and on_fit_start (the module may set torch flags there): what the steps run under.
        self.flags = {"torch_threads": torch.get_num_threads(), "deterministic_algorithms": torch.are_deterministic_algorithms_enabled(),
                      "fill_uninitialized_memory": bool(torch.utils.deterministic.fill_uninitialized_memory)}  # fmt: skip

    # ------------------------------------------------------------------ the step's hooks
    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        now = self._now()
        self._epoch = {"epoch": trainer.current_epoch, "started": now, "last_end": now, "images": 0, "steps": 0}
        self._previous_end = now

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int) -> None:
        if self.profile_steps and self._step_index == self.profile_start and self._profiler is None:
            self._profiler = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], record_shapes=False)
            self._profiler.__enter__()
        now = self._now()
        self._durations = {"data": now - (self._previous_end if self._previous_end is not None else now)}
        self._marks = {"start": now}
        if self._profiler is not None:
            self._profiled.add(self._step_index)
        self._begin_range("forward")

    def on_before_backward(self, trainer: L.Trainer, pl_module: L.LightningModule, loss: torch.Tensor) -> None:
        self._begin_range("backward")
        self._marks["backward"] = self._now()

    def on_after_backward(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if "backward" in self._marks:
            self._add("backward", self._marks.pop("backward"), self._now())
        self._end_range()

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int) -> None:
        # Callbacks are called in list order and this one is added last, so the EMA update has run.
        self._end_range()
        now = self._now()
        started = self._marks.get("start", now)
        record = {phase: 0.0 for phase in PHASES}
        record.update(self._durations)
        record["step"] = (now - started) + record["data"]
        record["other"] = record["step"] - sum(record[phase] for phase in TILING if phase != "other")
        record = {phase: round(1000.0 * value, 3) for phase, value in record.items()}
        images = _batch_size(batch)
        record.update(global_step=self._step_index, epoch=trainer.current_epoch, images=images, profiled=self._step_index in self._profiled)
        self.steps.append(record)
        if self._epoch is not None:
            self._epoch["images"] += images
            self._epoch["steps"] += 1
            self._epoch["last_end"] = now
        self._previous_end = now
        self._step_index += 1
        if self._profiler is not None and self._step_index >= self.profile_start + self.profile_steps:
            self._profiler.__exit__(None, None, None)
            self.report["profiler"] = self._profiler_summary(self._profiler, len(self._profiled))
            self._profiler = None

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._epoch is not None and self._epoch["steps"]:
            seconds = self._epoch["last_end"] - self._epoch["started"]
            self.epochs.append({"epoch": int(self._epoch["epoch"]), "steps": int(self._epoch["steps"]), "images": int(self._epoch["images"]),
                                "train_seconds": round(seconds, 3), "images_per_s": round(self._epoch["images"] / seconds, 3)})  # fmt: skip
        self._epoch = None

    # ------------------------------------------------------------------ results
    def _profiler_summary(self, profiler: torch.profiler.profile, steps: int) -> dict[str, Any]:
        averages = profiler.key_averages()
        aten = [event for event in averages if event.key.startswith("aten::")]
        phases = {event.key.removeprefix("phase::"): round(event.cpu_time_total / 1000.0 / steps, 3) for event in averages if event.key.startswith("phase::")}
        top = sorted(aten, key=lambda event: event.self_cpu_time_total, reverse=True)[: self.top_ops]
        return {
            "steps": steps,
            "aten_calls_per_step": round(sum(event.count for event in aten) / steps, 1),
            "fill_calls_per_step": round(sum(event.count for event in aten if event.key == "aten::fill_") / steps, 1),
            "phase_cpu_ms_per_step": phases,
            "top_ops_by_self_cpu": [{"op": event.key, "calls_per_step": round(event.count / steps, 1),
                                     "self_cpu_ms_per_step": round(event.self_cpu_time_total / 1000.0 / steps, 3)} for event in top],
        }  # fmt: skip

    def summary(self) -> dict[str, Any]:
        timed = [step for step in self.steps if step["global_step"] >= self.warmup_steps and not step["profiled"]]
        images = sum(step["images"] for step in timed)
        seconds = sum(step["step"] for step in timed) / 1000.0
        return {
            **self.report,
            "warmup_steps": self.warmup_steps, "timed_steps": len(timed),
            "images_per_s": round(images / seconds, 3) if seconds > 0 else None,
            "phases": summarise(timed), "epochs": self.epochs, "steps": self.steps,
            **self.flags,
        }  # fmt: skip

    def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._profiler is not None:  # fitting ended inside the profiled window
            self._profiler.__exit__(None, None, None)
            self.report["profiler"] = self._profiler_summary(self._profiler, max(len(self._profiled), 1))
            self._profiler = None
        for handle in self._handles:
            handle.remove()
        self._handles = []
        for owner, name in self._wrapped:
            if name in vars(owner):
                delattr(owner, name)
        self._wrapped = []
        if trainer.is_global_zero and self.out is not None:
            atomic_write_text(self.out, json.dumps(self.summary(), indent=1) + "\n")
