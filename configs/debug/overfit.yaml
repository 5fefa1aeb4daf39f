# @package _global_
# Overfit a few batches: the loss must go to ~0 and the val metrics to ~perfect, else the model or loss is broken.
#   vloc-train experiment=siamese_yolov5 debug=overfit
# The experiment's name stays in the run's path: outputs/<task>/<experiment>_debug_overfit/<time>/ (never a table row).
experiment_name: ${vloc_choice:experiment,default}_debug_overfit
trainer:
  overfit_batches: 4
  max_epochs: 30
  check_val_every_n_epoch: 5
