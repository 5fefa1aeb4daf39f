# Data-parallel over all GPUs of a node (and trainer.num_nodes nodes, e.g. under SLURM with hydra=submitit).
defaults:
  - default

accelerator: gpu
devices: -1
num_nodes: 1
strategy: ddp
sync_batchnorm: true
precision: 16-mixed
deterministic: false
