# Shared Trainer settings; the presets (cpu, gpu, ddp, ddp_cpu) override what differs.
_target_: lightning.pytorch.Trainer
default_root_dir: ${paths.output_dir}
min_epochs: 1
max_epochs: 10
accelerator: cpu
devices: 1
precision: 32-true
check_val_every_n_epoch: 1
log_every_n_steps: 5
num_sanity_val_steps: 1
# Reproducible from the seed (deterministic algorithms where the backend has them).
deterministic: true
# Checkpoints are written to a temporary file and renamed, so a killed run never leaves half a file.
plugins:
  - _target_: vloc_train.lit.callbacks.AtomicCheckpointIO
