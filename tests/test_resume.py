"""Kill -9 a training run after its first checkpoint, resume it, and get the uninterrupted run's numbers.

The fixture module uses dropout and shuffled batches, so equality needs the optimizer,
scheduler, EMA and RNG state (per-epoch reseeding) to survive the restart.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest
import torch
from spine_run import TINY, cli, popen

EPOCHS = 5
COMMON = [*TINY, "experiment_name=resume", f"trainer.max_epochs={EPOCHS}", "seed=11", "callbacks=[default,ema]",
          "callbacks.ema.decay=0.9", "callbacks.ema.warmup_steps=5", "logger=csv"]  # fmt: skip
STAGE_KEYS = ("val/auc_roc", "val/accuracy", "val/mean_score", "test/auc_roc", "test/accuracy", "test/mean_score")


def _checkpoint_epoch(path: Path) -> int | None:
    try:
        return int(torch.load(path, map_location="cpu", weights_only=True)["epoch"])
    except Exception:  # being written: AtomicCheckpointIO means this only happens before the first rename
        return None


@pytest.mark.slow
def test_kill_and_resume_matches_an_uninterrupted_run(tmp_path: Path) -> None:
    reference_dir, resumed_dir = tmp_path / "reference", tmp_path / "resumed"
    reference = cli("vloc-train", *COMMON, f"hydra.run.dir={reference_dir}", cwd=tmp_path, timeout=600)
    assert reference.returncode == 0, reference.stderr[-3000:]

    # Slow the steps down so the kill lands mid-run, right after the first checkpoint.
    process = popen("vloc-train", *COMMON, "+model.step_delay_s=0.15", f"hydra.run.dir={resumed_dir}", cwd=tmp_path)
    last = resumed_dir / "checkpoints" / "last.ckpt"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and process.poll() is None and _checkpoint_epoch(last) is None:
        time.sleep(0.05)
    assert process.poll() is None, "the run finished before it could be killed:\n" + (process.stdout.read() if process.stdout else "")
    os.kill(process.pid, signal.SIGKILL)
    process.wait(timeout=30)
    killed_at = _checkpoint_epoch(last)
    assert killed_at is not None and killed_at < EPOCHS - 1
    assert not (resumed_dir / "metrics.json").exists()

    resumed = cli("vloc-train", f"ckpt_path={last}", cwd=tmp_path, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    # Resuming continued the same run directory, with the run's own overrides.
    assert not (tmp_path / "outputs").exists()
    expected = json.loads((reference_dir / "metrics.json").read_text())
    actual = json.loads((resumed_dir / "metrics.json").read_text())
    assert actual["global_step"] == expected["global_step"] == EPOCHS * 12
    for key in STAGE_KEYS:
        assert actual[key] == pytest.approx(expected[key], abs=1e-6), key
    final_reference = torch.load(reference_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    final_resumed = torch.load(last, map_location="cpu", weights_only=True)
    for name, tensor in final_reference["state_dict"].items():
        torch.testing.assert_close(final_resumed["state_dict"][name], tensor, rtol=0, atol=1e-6, msg=name)
    reference_momenta = final_reference["optimizer_states"][0]["state"]
    for index, state in final_resumed["optimizer_states"][0]["state"].items():
        torch.testing.assert_close(state["momentum_buffer"], reference_momenta[index]["momentum_buffer"], rtol=0, atol=1e-6)
    assert final_resumed["lr_schedulers"] == final_reference["lr_schedulers"]
