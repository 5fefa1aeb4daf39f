"""Callbacks and plugins of the training spine.

- :class:`AtomicCheckpointIO`: Lightning's own save goes through an fsspec transaction
  whose temporary file lives in the system temp dir, so the final move can be a
  cross-device copy that a ``kill -9`` interrupts half-way. This writes next to the
  target, fsyncs and ``os.replace``-s: a reader sees the old or the whole new file.
- :class:`EMA`: exponential moving average of the weights. Validation and test run on
  the average; checkpoints hold the average as ``state_dict`` (what eval and export
  use) and the raw weights in the callback state (what resuming continues from).
- :class:`EpochSeed`: reseeds every RNG at each training epoch start from (seed, epoch),
  so epoch k shuffles and augments identically in a resumed and an uninterrupted run.
- :class:`TensorBoardSamples`: a few input images per validation epoch to TensorBoard.
"""

from __future__ import annotations

import math
import os
from typing import Any

import lightning as L
import torch
from lightning.fabric.utilities.seed import seed_everything
from lightning.pytorch.loggers import TensorBoardLogger
from lightning.pytorch.plugins.io import TorchCheckpointIO
from vloc_runtime.formats import atomic_open


class AtomicCheckpointIO(TorchCheckpointIO):
    """torch.save to a temporary file in the checkpoint's directory, fsync, then os.replace."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | os.PathLike, storage_options: Any = None) -> None:
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} takes no storage_options, got {storage_options!r}")
        with atomic_open(path) as handle:
            torch.save(checkpoint, handle)


def _carried_buffers(module: torch.nn.Module) -> tuple[str, ...]:
    """The buffers a module's validation chooses (never averaged by :class:`EMA`)."""
    return tuple(getattr(module, "ema_carried_buffers", ()))


def _float_state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {name: tensor.detach().clone() for name, tensor in module.state_dict().items()}


class EMA(L.Callback):
    """Exponential moving average of all floating-point weights and buffers.

    The effective decay ramps up as ``decay * (1 - exp(-step / warmup_steps))`` so the
    average is not dominated by the random initialisation early in training. Each batch's
    update is one ``torch._foreach_lerp_`` over lists of the module's tensors and their averages,
    cached once per epoch (no ``state_dict()`` per step, no kernel per tensor); integer buffers
    (BatchNorm's batch counters) are copied.

    Buffers a module names in ``ema_carried_buffers`` are values validation chooses, not weights (the
    Siamese distance threshold): they are never averaged, and what validation writes into them while
    the average is swapped in is kept in both the average and the raw weights.
    """

    def __init__(self, decay: float = 0.999, warmup_steps: int = 100):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"EMA decay must be in (0, 1), got {decay}")
        self.decay = decay
        self.warmup_steps = max(int(warmup_steps), 1)
        self.average: dict[str, torch.Tensor] | None = None
        self.updates = 0
        self._raw_backup: dict[str, torch.Tensor] | None = None
        self._raw_to_restore: dict[str, torch.Tensor] | None = None
        # (module tensors, their averages) for the floating-point entries, then for the others.
        self._floating: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None
        self._integral: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None

    def current_decay(self) -> float:
        return self.decay * (1.0 - math.exp(-self.updates / self.warmup_steps))

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._raw_to_restore is not None:
            # Resumed: the checkpoint's state_dict was the average; training continues from the raw weights.
            pl_module.load_state_dict(self._raw_to_restore)
            self._raw_to_restore = None
        if self.average is None:
            self.average = _float_state(pl_module)
        self.average = {name: tensor.to(pl_module.device) for name, tensor in self.average.items()}
        self._floating = self._integral = None

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._floating = self._integral = None  # re-read the module's tensors (cheap, once an epoch)

    def _cache_tensors(self, pl_module: L.LightningModule) -> None:
        """The module's tensors (views sharing the parameters' and buffers' storage) beside their averages."""
        assert self.average is not None
        current = pl_module.state_dict()
        carried = set(_carried_buffers(pl_module))
        floating = [name for name, tensor in current.items() if tensor.dtype.is_floating_point and name not in carried]
        integral = [name for name, tensor in current.items() if not tensor.dtype.is_floating_point and name not in carried]
        self._floating = ([current[name] for name in floating], [self.average[name] for name in floating])
        self._integral = ([current[name] for name in integral], [self.average[name] for name in integral])

    @torch.no_grad()
    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int) -> None:
        assert self.average is not None
        if self._floating is None or self._integral is None:
            self._cache_tensors(pl_module)
        assert self._floating is not None and self._integral is not None
        self.updates += 1
        decay = self.current_decay()
        # average += (1 - decay) * (current - average), i.e. decay * average + (1 - decay) * current
        torch._foreach_lerp_(self._floating[1], self._floating[0], 1.0 - decay)
        if self._integral[0]:
            torch._foreach_copy_(self._integral[1], self._integral[0])

    def _swap_in_average(self, pl_module: L.LightningModule) -> None:
        if self.average is None or self._raw_backup is not None:
            return
        self._raw_backup = _float_state(pl_module)
        pl_module.load_state_dict(self.average)

    def _swap_out_average(self, pl_module: L.LightningModule) -> None:
        if self._raw_backup is not None:
            assert self.average is not None
            carried = _carried_buffers(pl_module)
            state = pl_module.state_dict() if carried else {}
            for name in carried:
                chosen = state[name].detach().clone()
                self._raw_backup[name] = chosen
                self.average[name] = chosen.clone()
            pl_module.load_state_dict(self._raw_backup)
            self._raw_backup = None

    def on_validation_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.state.fn == "fit":
            self._swap_in_average(pl_module)

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # Runs before ModelCheckpoint (Lightning calls checkpoint callbacks last), so the raw
        # weights are back in the module when the checkpoint is written.
        self._swap_out_average(pl_module)

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]) -> None:
        if self.average is not None and self._raw_backup is None:
            checkpoint["state_dict"] = {name: tensor.detach().clone() for name, tensor in self.average.items()}

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        self._module = pl_module

    def state_dict(self) -> dict[str, Any]:
        # The raw (non-averaged) weights travel in the callback state so a resumed run
        # continues training from them, not from the average in the checkpoint's state_dict.
        module = getattr(self, "_module", None)
        raw = self._raw_backup if self._raw_backup is not None else (_float_state(module) if module is not None else None)
        return {"average": self.average, "updates": self.updates, "raw": raw}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.average = state_dict.get("average")
        self.updates = int(state_dict.get("updates", 0))
        self._raw_to_restore = state_dict.get("raw")


class EpochSeed(L.Callback):
    """Seed torch, numpy and random with ``seed + epoch`` before each training epoch's data is drawn.

    Lightning creates an epoch's DataLoader iterator (which draws the shuffle order and the
    workers' base seed from the global RNG) right after ``on_train_epoch_start``, except for
    the first epoch after a resume, whose iterator is created before that hook; for that
    epoch the reseed happens in ``on_fit_start`` instead (the sanity check in between runs
    under ``isolate_rng``), and ``on_train_epoch_start`` leaves the RNG alone.
    """

    def __init__(self, seed: int = 0):
        self.seed = int(seed)
        self._resume_epoch: int | None = None
        self._seeded_epoch: int | None = None

    def _reseed(self, trainer: L.Trainer, epoch: int) -> None:
        seed_everything(self.seed + epoch + 1000 * trainer.global_rank, workers=True, verbose=False)
        self._seeded_epoch = epoch

    def on_load_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]) -> None:
        progress = checkpoint.get("loops", {}).get("fit_loop", {}).get("epoch_progress", {}).get("current", {})
        # Epochs whose training batches are done; the resumed run's next epoch has this index.
        self._resume_epoch = int(progress.get("processed", int(checkpoint.get("epoch", -1)) + 1))

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._resume_epoch is not None:
            self._reseed(trainer, self._resume_epoch)
            self._resume_epoch = None

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._seeded_epoch != trainer.current_epoch:
            self._reseed(trainer, trainer.current_epoch)


class TensorBoardSamples(L.Callback):
    """Log the module's ``tensorboard_samples(batch)`` for the first validation batch of an epoch."""

    def __init__(self, every_n_epochs: int = 1):
        self.every_n_epochs = max(int(every_n_epochs), 1)

    def on_validation_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int, dataloader_idx: int = 0
    ) -> None:
        if batch_idx != 0 or trainer.sanity_checking or trainer.current_epoch % self.every_n_epochs:
            return
        samples_of = getattr(pl_module, "tensorboard_samples", None)
        if samples_of is None:
            return
        for logger in trainer.loggers:
            if isinstance(logger, TensorBoardLogger):
                for tag, image in samples_of(batch).items():
                    logger.experiment.add_image(tag, image, global_step=trainer.global_step)
