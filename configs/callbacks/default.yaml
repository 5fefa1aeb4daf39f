defaults:
  - model_checkpoint
  - lr_monitor
  - rich_progress_bar
  - tensorboard_samples
  - epoch_seed
