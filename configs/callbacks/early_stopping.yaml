# Optional: callbacks=[default,early_stopping] or +callbacks=early_stopping.
early_stopping:
  _target_: lightning.pytorch.callbacks.EarlyStopping
  monitor: ${task.monitor}
  mode: ${task.monitor_mode}
  patience: 10
  min_delta: 0.0
