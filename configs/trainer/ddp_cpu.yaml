# Two CPU processes with the gloo backend: exercises the distributed code path on any machine.
defaults:
  - default

accelerator: cpu
devices: 2
num_nodes: 1
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: gloo
  find_unused_parameters: false
# SyncBatchNorm needs CUDA; on CPU each process keeps its own BatchNorm statistics.
sync_batchnorm: false
