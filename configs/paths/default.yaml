# Where things live. root_dir is the directory vloc-* was started from (Hydra does not chdir).
root_dir: ${hydra:runtime.cwd}
data_dir: ${paths.root_dir}/datasets
log_dir: ${paths.root_dir}/outputs
# This run's directory (outputs/<task>/<experiment>/<time>/ or multirun/<date>/<time>/<job>/).
output_dir: ${hydra:runtime.output_dir}
checkpoint_dir: ${paths.output_dir}/checkpoints
plots_dir: ${paths.output_dir}/plots
