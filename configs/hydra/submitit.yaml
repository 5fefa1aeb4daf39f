# SLURM sweeps: vloc-train -m hydra=submitit hydra.launcher.partition=gpu experiment=a,b
# One SLURM job per sweep point; combine with trainer=ddp for several GPUs per job.
defaults:
  - default
  - override launcher: submitit_slurm

launcher:
  submitit_folder: ${hydra.sweep.dir}/.submitit/%j
  timeout_min: 1440
  nodes: 1
  tasks_per_node: 1
  gpus_per_node: 1
  cpus_per_task: 8
  mem_gb: 32
  partition: null
  name: vloc-${experiment_name}
