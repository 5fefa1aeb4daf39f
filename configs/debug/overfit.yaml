# @package _global_
# Overfit a few batches: the loss must go to ~0 and the val metrics to ~perfect, else the model or loss is broken.
#   vloc-train experiment=siamese_yolov5 debug=overfit
experiment_name: debug_overfit
trainer:
  overfit_batches: 4
  max_epochs: 30
  check_val_every_n_epoch: 5
