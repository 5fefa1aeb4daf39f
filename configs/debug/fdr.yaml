# @package _global_
# Fast dev run: one train, val and test batch, no checkpoints or loggers. Catches wiring bugs in seconds.
#   vloc-train experiment=siamese_yolov5 debug=fdr
# The experiment's name stays in the run's path: outputs/<task>/<experiment>_debug_fdr/<time>/ (never a table row).
experiment_name: ${vloc_choice:experiment,default}_debug_fdr
test: true
trainer:
  fast_dev_run: true
  max_epochs: 1
  num_sanity_val_steps: 0
