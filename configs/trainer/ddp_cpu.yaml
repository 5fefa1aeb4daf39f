# Two CPU processes with the gloo backend: exercises the distributed code path on any machine.
# Val/test metrics are reduced over the processes before they are logged, monitored or written:
# they equal a one-process run's (tests/test_ddp_metrics.py).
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
