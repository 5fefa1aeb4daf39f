# Run directories of DESIGN.md and a train.log in each; the basic (sequential) launcher.
defaults:
  - override hydra_logging: default
  - override job_logging: default

run:
  dir: ${paths.log_dir}/${oc.select:task.name,none}/${experiment_name}/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  dir: ${paths.root_dir}/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
job_logging:
  handlers:
    file:
      filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
