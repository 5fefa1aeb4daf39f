# @package _global_
# A short real run: few batches per epoch, few epochs, checkpoints and logs as usual.
#   vloc-train experiment=siamese_yolov5 debug=limit
# The experiment's name stays in the run's path: outputs/<task>/<experiment>_debug_limit/<time>/ (never a table row).
experiment_name: ${vloc_choice:experiment,default}_debug_limit
trainer:
  max_epochs: 2
  limit_train_batches: 5
  limit_val_batches: 3
  limit_test_batches: 3
