# checkpoints/last.ckpt after every epoch and checkpoints/best.ckpt on the task's monitored metric.
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.checkpoint_dir}
  filename: best
  monitor: ${task.monitor}
  mode: ${task.monitor_mode}
  save_top_k: 1
  save_last: true
  every_n_epochs: 1
  auto_insert_metric_name: false
  enable_version_counter: false
