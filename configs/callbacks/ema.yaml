# Optional exponential moving average of the weights, used for validation, test and checkpoints.
ema:
  _target_: vloc_train.lit.callbacks.EMA
  decay: 0.999
  warmup_steps: 100
